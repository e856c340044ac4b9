"""Pearl simulator edge: Meta-World / LIBERO drivers, clients of the Rust policy server."""
__version__ = "0.1.0"
