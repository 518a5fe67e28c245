# @package model
intrinsics: fixed
