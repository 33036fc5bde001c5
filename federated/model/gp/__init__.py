"""The Gaussian process (paper §4.1): kernel, likelihood, predictor, Algorithm 2 training."""
