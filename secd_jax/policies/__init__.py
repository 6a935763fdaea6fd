"""Policies behind one surface (`secd_jax.policies.base.Policy`): SECD variants A-D and baselines."""

from secd_jax.policies import base, secd
from secd_jax.policies.base import NetworkConfig, Policy
from secd_jax.policies.secd import SECDConfig

__all__ = ["base", "secd", "NetworkConfig", "Policy", "SECDConfig"]
