//! Continual-learning regularizers: RMAS, MAS, PKD, RKD, AKD, KD, EWC, SI.
