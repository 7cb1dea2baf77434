//! Fast CPU kernels as candle custom ops: conv2d, max-pool with indices, bias+ReLU.
