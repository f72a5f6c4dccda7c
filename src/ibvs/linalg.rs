//! Pseudo-inverse and conditioning, by SVD.
//!
//! The interaction matrix of four points is 8x6 (or 8x4 after the 4-DOF
//! reduction). Near singular configurations (points nearly collinear, camera
//! on the cylinder of singularities) its smallest singular value collapses;
//! the threshold decides which directions are left uncommanded instead of
//! being amplified into huge velocities.

use nalgebra::DMatrix;

use super::IbvsError;

/// Default relative singular-value threshold: singular values below
/// `threshold * sigma_max` are treated as zero.
pub const DEFAULT_PINV_THRESHOLD: f64 = 1e-6;

/// Result of a thresholded SVD pseudo-inverse.
#[derive(Debug, Clone)]
pub struct PseudoInverse {
    pub matrix: DMatrix<f64>,
    /// Number of singular values kept.
    pub rank: usize,
    /// All singular values, largest first.
    pub singular_values: Vec<f64>,
}

impl PseudoInverse {
    /// sigma_max / sigma_min over all singular values (infinite when rank
    /// deficient), the conditioning the paper plots.
    pub fn condition_number(&self) -> f64 {
        condition_from_singular_values(&self.singular_values)
    }
}

fn condition_from_singular_values(sv: &[f64]) -> f64 {
    let max = sv.iter().cloned().fold(0.0_f64, f64::max);
    let min = sv.iter().cloned().fold(f64::INFINITY, f64::min);
    if min <= 0.0 || !min.is_finite() {
        f64::INFINITY
    } else {
        max / min
    }
}

/// Moore-Penrose pseudo-inverse by SVD, zeroing singular values below
/// `relative_threshold * sigma_max`.
pub fn pseudo_inverse(m: &DMatrix<f64>, relative_threshold: f64) -> Result<PseudoInverse, IbvsError> {
    if !m.iter().all(|v| v.is_finite()) {
        return Err(IbvsError::NonFinite("matrix to invert"));
    }
    if !(relative_threshold.is_finite() && relative_threshold >= 0.0) {
        return Err(IbvsError::InvalidParameter(format!(
            "pseudo-inverse threshold {relative_threshold} must be finite and >= 0"
        )));
    }
    let svd = m.clone().svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(IbvsError::NonFinite("SVD")),
    };
    let mut singular_values: Vec<f64> = svd.singular_values.iter().cloned().collect();
    let sigma_max = singular_values.iter().cloned().fold(0.0_f64, f64::max);
    let cutoff = relative_threshold * sigma_max;
    let mut sigma_inv = DMatrix::<f64>::zeros(v_t.nrows(), u.ncols());
    let mut rank = 0;
    for (i, &s) in svd.singular_values.iter().enumerate() {
        if s > cutoff && s > 0.0 {
            sigma_inv[(i, i)] = 1.0 / s;
            rank += 1;
        }
    }
    let matrix = v_t.transpose() * sigma_inv * u.transpose();
    singular_values.sort_by(|a, b| b.partial_cmp(a).unwrap_or(std::cmp::Ordering::Equal));
    Ok(PseudoInverse {
        matrix,
        rank,
        singular_values,
    })
}

/// The damped least-squares inverse `V diag(s / (s^2 + damping^2)) U^T`
/// (Levenberg-Marquardt): the directions with a singular value well
/// above `damping` are inverted as by the pseudo-inverse, those below are
/// attenuated instead of amplified (a poorly observable motion such as a
/// lateral offset with a compensating yaw, which a pixel of corner noise
/// would otherwise turn into tenths of a m/s). `damping = 0` is the
/// pseudo-inverse without a threshold.
pub fn damped_inverse(m: &DMatrix<f64>, damping: f64) -> Result<PseudoInverse, IbvsError> {
    if !m.iter().all(|v| v.is_finite()) {
        return Err(IbvsError::NonFinite("matrix to invert"));
    }
    if !(damping.is_finite() && damping >= 0.0) {
        return Err(IbvsError::InvalidParameter(format!(
            "damping {damping} must be finite and >= 0"
        )));
    }
    let svd = m.clone().svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(IbvsError::NonFinite("SVD")),
    };
    let mut sigma_inv = DMatrix::<f64>::zeros(v_t.nrows(), u.ncols());
    let mut rank = 0;
    for (i, &s) in svd.singular_values.iter().enumerate() {
        if s > 0.0 {
            sigma_inv[(i, i)] = s / (s * s + damping * damping);
            rank += 1;
        }
    }
    let mut singular_values: Vec<f64> = svd.singular_values.iter().cloned().collect();
    singular_values.sort_by(|a, b| b.partial_cmp(a).unwrap_or(std::cmp::Ordering::Equal));
    Ok(PseudoInverse {
        matrix: v_t.transpose() * sigma_inv * u.transpose(),
        rank,
        singular_values,
    })
}

/// Condition number sigma_max / sigma_min of a matrix (infinite when singular).
pub fn condition_number(m: &DMatrix<f64>) -> f64 {
    if !m.iter().all(|v| v.is_finite()) {
        return f64::NAN;
    }
    let sv: Vec<f64> = m.clone().singular_values().iter().cloned().collect();
    condition_from_singular_values(&sv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn matrix_strategy(rows: usize, cols: usize) -> impl Strategy<Value = DMatrix<f64>> {
        proptest::collection::vec(-3.0..3.0f64, rows * cols).prop_map(move |v| DMatrix::from_row_slice(rows, cols, &v))
    }

    #[test]
    fn damping_attenuates_only_the_small_singular_values() {
        let m = DMatrix::from_row_slice(3, 2, &[3.0, 0.0, 0.0, 0.05, 0.0, 0.0]);
        let plain = pseudo_inverse(&m, DEFAULT_PINV_THRESHOLD).unwrap().matrix;
        let undamped = damped_inverse(&m, 0.0).unwrap().matrix;
        assert!((plain - &undamped).norm() < 1e-12);
        let d = damped_inverse(&m, 0.2).unwrap().matrix;
        assert!((d[(0, 0)] - 3.0 / (9.0 + 0.04)).abs() < 1e-12);
        assert!((d[(1, 1)] - 0.05 / (0.0025 + 0.04)).abs() < 1e-12);
        assert!(d[(1, 1)] < 0.1 * undamped[(1, 1)]);
        assert!(damped_inverse(&m, -1.0).is_err());
    }

    proptest! {
        // The four Penrose identities characterise the pseudo-inverse uniquely.
        #[test]
        fn penrose_identities_hold(a in matrix_strategy(8, 6)) {
            let p = pseudo_inverse(&a, 1e-12).unwrap();
            let x = &p.matrix;
            // nalgebra's SVD reconstructs A only to ~1e-8 when two singular
            // values nearly coincide (proptest-regressions/ibvs/linalg.txt
            // holds such a matrix: 6.479 and 6.475), far above machine
            // precision but harmless for a law computed to 1e-6.
            let tol = 1e-6 * (1.0 + p.condition_number().min(1e6));
            prop_assert!((&a * x * &a - &a).abs().max() < tol);
            prop_assert!((x * &a * x - x).abs().max() < tol);
            prop_assert!(((&a * x).transpose() - &a * x).abs().max() < tol);
            prop_assert!(((x * &a).transpose() - x * &a).abs().max() < tol);
        }
    }

    #[test]
    fn rank_deficient_matrix_is_detected() {
        // Two identical rows: rank 1.
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 1.0, 2.0]);
        let p = pseudo_inverse(&a, 1e-9).unwrap();
        assert_eq!(p.rank, 1);
        assert!(p.condition_number().is_infinite() || p.condition_number() > 1e12);
        assert!(p.matrix.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn condition_of_identity_is_one() {
        let a = DMatrix::<f64>::identity(6, 6);
        assert!((condition_number(&a) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn nan_is_rejected() {
        let a = DMatrix::from_row_slice(1, 2, &[f64::NAN, 1.0]);
        assert!(pseudo_inverse(&a, 1e-6).is_err());
    }
}
