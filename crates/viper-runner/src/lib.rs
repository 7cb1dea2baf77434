//! The continual trainer behind `viper train` and the shared pieces of the `viper` CLI.
