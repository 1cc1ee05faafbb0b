"""Training of the learned components: the PWC-Net flow of Sec. II-D on simulator data.

Unlike :mod:`nudgeseg.perception`, this package may import the simulator (it makes
its own training data) and files; it needs PyTorch.
"""
