//! fhec-approx: polynomial approximations of the non-polynomial ops, in plain f64 (no cryptography, no IR).
//!
//! - [`compg`]: CompG sign (Cheon, Kim, Kim, eprint 2019/1234): `f_n^(df) o g_n^(dg)` and a chooser of
//!   `(n, dg, df)` for a target precision; [`relu`] builds ReLU from it.
//! - [`minimax_sign`]: composite minimax sign (Lee, Lee, Kim, No, eprint 2020/834) as the alternative.
//! - [`remez`]: minimax fits by the Remez exchange, odd (tanh) and general (sigmoid).
//! - [`chebyshev`]: Chebyshev interpolation and Clenshaw evaluation; [`evalmod`] the bootstrapping sine.
//! - [`plan`]: evaluation plans (ciphertext products, constant products, additions) with depth and
//!   multiplication counts, and the f64 executor that the compiler's simulator uses.
//!
//! See docs/approximations.md for sources, depths and measured errors.
//!
//! ```
//! use fhec_approx::{remez, CompgRelu};
//!
//! // ReLU for |y| <= 4 at alpha = 10 bits, eps = 2^-8: CompG n = 3, (dg, df) = (3, 3), the product by u
//! // fused into the last f_3 (no level of its own).
//! let relu = CompgRelu::new(4.0, 10.0, 2f64.powi(-8))?;
//! let plan = relu.plan()?; // input u = y / 4
//! assert_eq!((plan.depth, plan.ct_mults), (18, 34));
//! let y = 1.5;
//! assert!((plan.execute(y / 4.0)? - y).abs() <= relu.error_bound()?);
//!
//! // Tanh on the calibrated domain [-2, 2]: the degree-7 odd minimax, depth 3 with 5 products.
//! let tanh = remez::odd_minimax(f64::tanh, 2.0, 7)?;
//! let p = tanh.plan()?;
//! assert_eq!((p.depth, p.ct_mults), (3, 5));
//! assert!((p.execute(0.5)? - 0.5f64.tanh()).abs() <= tanh.max_error);
//! # Ok::<(), fhec_approx::ApproxError>(())
//! ```

// Tests may unwrap (team brief); library code returns errors.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub mod chebyshev;
pub mod compg;
pub mod error;
pub mod evalmod;
pub mod grid;
pub mod minimax_sign;
pub mod plan;
pub mod poly;
pub mod relu;
pub mod remez;

pub use chebyshev::ChebSeries;
pub use compg::CompG;
pub use error::{ApproxError, Result};
pub use evalmod::ScaledCosine;
pub use minimax_sign::{CompositeSign, MinimaxRelu};
pub use plan::{Checkpoint, EvalPlan, PlanBuilder, PlanOptions, Step};
pub use poly::{OddPoly, Poly};
pub use relu::{CompgRelu, ReluPlanPair};
pub use remez::{Minimax, OddMinimax};
