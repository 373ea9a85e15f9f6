# No refinement: the network's poses are the output (no map is built at the end of training)
_target_: null
