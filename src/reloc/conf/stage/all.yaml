# The three stages of the dual-stream network in one process
name: all
