//! Tuple miners for triplet training: random, hard, adaptive (VIPeR), smart. No tensor dependency.
