"""The learned steering policy: network and normaliser (`mlp`), the controller adapter (`controller`) and
the fixed safety filter (`safety`)."""

from llpl.policy.mlp import Normaliser, Policy, PolicyFileError, PolicyNet
from llpl.policy.safety import SafetyConfig, SafetyFilter

__all__ = ["Normaliser", "Policy", "PolicyFileError", "PolicyNet", "SafetyConfig", "SafetyFilter"]
