# @package _global_
# Alias of `debug=smoke` (conf/debug/smoke.yaml), kept for the command lines and tests that
# name it as a preset: `dpnlab train experiment=smoke`.
defaults:
  - /debug/smoke
