"""The Gaussian process (paper §4.1) of named parts: its kernels, its means, the likelihood and predictor, Algorithm 2 training."""
