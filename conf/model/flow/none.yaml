# @package model
flow: null
