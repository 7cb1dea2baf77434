//! Holds no code: the end-to-end tests live in `tests/tests/*.rs` and use the public APIs only.
