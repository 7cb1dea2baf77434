//! One module per subcommand group; each exposes an `Args` type and `run(args)`.

pub mod dataset;
pub mod describe;
pub mod gpu_check;
pub mod metrics;
pub mod model;
pub mod pretrain;
pub mod synth;
pub mod train;
