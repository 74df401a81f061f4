# Algorithm 1: start from a randomly initialised network.
name: none
demo_file: null
