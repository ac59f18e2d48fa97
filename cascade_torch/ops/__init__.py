"""Pure, scriptable tensor kernels shared by training and the fast runtime.

No state and no configuration here: every function takes tensors (and plain
ints/floats) and returns tensors, so the eager model, the trainer and the
compiled runtime call the same code.
"""
