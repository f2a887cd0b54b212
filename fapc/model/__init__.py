"""The networks: 2D encoders, the fusion-aware point convolution, the classifier."""
