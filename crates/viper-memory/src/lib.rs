//! Replay memories for continual place recognition: naive FIFO, multi-stage bank, balanced pair memory. No tensor dependency.
