"""gsplatvnm: image-goal navigation guided by 3D Gaussian Splatting, as an MCAP-log-driven pipeline."""

__version__ = "0.1.0"
