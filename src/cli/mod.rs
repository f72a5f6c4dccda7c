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

/// A rejection's reason with each of its numbers (NaN included) written
/// `#`, so that alike reasons group (the `--reasons` counts of `eval` and
/// `eval-scenes`) and still read as sentences.
pub fn reason_key(reason: &str) -> String {
    let mut out = String::with_capacity(reason.len());
    let mut rest = reason;
    while let Some(c) = rest.chars().next() {
        let number_len = if let Some(tail) = rest.strip_prefix("NaN") {
            Some(rest.len() - tail.len())
        } else if c.is_ascii_digit() || (matches!(c, '-' | '.') && rest[1..].starts_with(|d: char| d.is_ascii_digit()))
        {
            Some(
                rest.find(|d: char| !(d.is_ascii_digit() || d == '.' || d == '-'))
                    .unwrap_or(rest.len())
                    .max(1),
            )
        } else {
            None
        };
        match number_len {
            Some(n) => {
                out.push('#');
                rest = &rest[n..];
            }
            None => {
                out.push(c);
                rest = &rest[c.len_utf8()..];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::reason_key;

    #[test]
    fn reasons_that_differ_only_in_their_numbers_share_a_key_that_still_reads() {
        let a = "the aligned print does not match the frame (score 0.41, turned NaN, needs 0.5 and more than turned)";
        let b = "the aligned print does not match the frame (score -0.02, turned 0.63, needs 0.5 and more than turned)";
        assert_eq!(reason_key(a), reason_key(b));
        assert_eq!(
            reason_key(a),
            "the aligned print does not match the frame (score #, turned #, needs # and more than turned)"
        );
        assert_eq!(
            reason_key("a corner moved 137.1 px: diverged"),
            "a corner moved # px: diverged"
        );
        // Words with digits or dashes inside are not numbers' neighbours.
        assert_eq!(reason_key("side-ratio of rgb8 frames"), "side-ratio of rgb# frames");
        assert_ne!(reason_key("gain 0.02"), reason_key("gain too low"));
    }
}
