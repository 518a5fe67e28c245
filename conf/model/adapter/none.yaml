# @package model
adapter: null
