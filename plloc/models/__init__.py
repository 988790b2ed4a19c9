"""UPAL network modules and checkpoint loading."""

from .upal import UPAL, dkd
from .weights import build_from_state_dict, load_network

__all__ = ["UPAL", "build_from_state_dict", "dkd", "load_network"]
