//! The crate's one error type.

/// Everything that can go wrong when fitting, choosing or planning an approximation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApproxError {
    /// An interval that is empty, reversed or not finite.
    #[error(
        "invalid interval [{lo}, {hi}] for {what}: need finite lo < hi (and lo >= 0 where stated)"
    )]
    InvalidInterval {
        what: &'static str,
        lo: f64,
        hi: f64,
    },

    /// A degree the method cannot use.
    #[error("invalid degree {degree} for {what}: {reason}")]
    InvalidDegree {
        what: &'static str,
        degree: usize,
        reason: &'static str,
    },

    /// A parameter outside its meaningful range.
    #[error("invalid parameter {name} = {value} for {what}: {reason}")]
    InvalidParameter {
        what: &'static str,
        name: &'static str,
        value: f64,
        reason: &'static str,
    },

    /// The function to approximate returned NaN or infinity.
    #[error(
        "{what}: the function is not finite at x = {x}; fit it on an interval where it is finite"
    )]
    NonFinite { what: &'static str, x: f64 },

    /// The Remez linear system had no usable solution (reference points too close, or degree too high).
    #[error("remez: singular linear system at iteration {iteration} (degree {degree}); lower the degree or widen the interval")]
    SingularSystem { iteration: usize, degree: usize },

    /// The Remez exchange did not find enough alternation points.
    #[error("remez: only {found} alternation points of the {needed} needed at iteration {iteration}; the degree is too high for f64 on this interval")]
    TooFewAlternations {
        iteration: usize,
        found: usize,
        needed: usize,
    },

    /// The Remez exchange did not settle within its iteration budget.
    #[error("remez: no convergence after {iterations} iterations (levelled error {levelled:e}, max error {max_error:e})")]
    NoConvergence {
        iterations: usize,
        levelled: f64,
        max_error: f64,
    },

    /// No CompG composition within the search limits reaches the precision.
    #[error("compg: no (n, dg, df) with dg, df <= {max_compositions} reaches {alpha_bits} bits for |u| >= {eps:e}; lower the precision or raise eps (the calibrated bound)")]
    CompgUnreachable {
        alpha_bits: f64,
        eps: f64,
        max_compositions: u32,
    },

    /// No CompG composition within the search limits makes the ReLU residual small enough.
    #[error("compg relu: no (n, dg, df) with dg, df <= {max_compositions} keeps max u |1 - p(u)| below {max_residual:e} (the best reaches {best:e}); raise the error target or narrow the calibrated bound")]
    ReluResidualUnreachable {
        max_residual: f64,
        best: f64,
        max_compositions: u32,
    },

    /// A polynomial with no non-constant term cannot be turned into a ciphertext plan.
    #[error("plan: the polynomial is constant ({value}); fold it as a plaintext constant instead")]
    ConstantPolynomial { value: f64 },

    /// A plan step refers to a value that does not exist yet.
    #[error("plan: step {step} refers to value {value}, which is not defined before it")]
    DanglingValue { step: usize, value: usize },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ApproxError>;
