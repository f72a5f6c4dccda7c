//! Library side of the `deep_ibvs` command: everything testable without
//! spawning the binary.

pub mod dataset;
pub mod law;
pub mod sim;
