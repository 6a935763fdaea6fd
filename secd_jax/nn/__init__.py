"""Hand-written networks: layers (NWC), DP's conditional 1D U-Net, observation encoders."""

from secd_jax.nn import encoders, layers, unet

__all__ = ["encoders", "layers", "unet"]
