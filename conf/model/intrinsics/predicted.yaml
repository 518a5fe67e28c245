# @package model
intrinsics: predicted
