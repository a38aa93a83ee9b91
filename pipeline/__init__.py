"""gsplatvnm: image-goal navigation guided by 3D Gaussian Splatting, as an MCAP-log-driven pipeline."""

from pipeline.core.isa import pin_cpu_isa

pin_cpu_isa()  # before anything imports numpy or torch: one instruction set on every x86-64 machine

__version__ = "0.1.0"
