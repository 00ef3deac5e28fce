"""needled: control daemon for the MRI-compatible needle-positioning robot."""

__version__ = "0.1.0"
