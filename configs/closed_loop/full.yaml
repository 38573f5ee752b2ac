# @package _global_
# The full closed-loop evaluation: the settings of configs/closed_loop.yaml as they are.
