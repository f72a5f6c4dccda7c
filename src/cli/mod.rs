//! Library side of the `deep_ibvs` command: everything testable without
//! spawning the binary.

pub mod annotate;
pub mod bench;
pub mod dataset;
pub mod detect;
pub mod eval;
pub mod law;
pub mod print;
pub mod replay;
pub mod report;
pub mod scenes;
pub mod sim;
pub mod teach;

/// A rejection's reason without its numbers, so that alike reasons group
/// (the `--reasons` counts of `eval` and `eval-scenes`).
pub fn reason_key(reason: &str) -> String {
    reason.chars().filter(|c| !c.is_ascii_digit() && *c != '.').collect()
}
