"""COP Studio: control & observability-aware planning for a quadrotor (Böhm et al., ICRA 2022)."""

__version__ = "0.1.0"
