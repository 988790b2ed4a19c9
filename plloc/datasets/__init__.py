"""Dataset readers (ETH3D) and evaluation protocols. Download scripts: ``datasets/``."""
