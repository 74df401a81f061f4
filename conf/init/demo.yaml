# Algorithm 2: prior policy initialisation from L demonstration transitions, then K target updates.
# demo_file: null records L transitions from the task's scripted non-expert demonstrator
# (cached under runs/demos/); a path loads (and validates) a file written by `dpnlab demo`.
name: demo
demo_file: null
