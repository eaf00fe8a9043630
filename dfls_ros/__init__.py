"""dfls_ros: emulation and adaptive MPC of an engine-driven ducted fan lift test bench."""

__version__ = "0.1.0"
