"""Hand-written kernels, each beside the pure-JAX function it must equal."""
