"""lidpm model: sparse convolution, network, diffusion, samplers, training."""
