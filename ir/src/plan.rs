//! The ciphertext-op plan: what the compiler emits and the runtime executes.
//!
//! A plan is a straight-line program over CKKS ciphertexts in SSA form. Every instruction defines one
//! ciphertext value ([`CtId`]) and carries the level and (nominal, log2) scale that value has, so the
//! runtime can check each step against the compiler's {level, scale} simulation. Plaintext constants are
//! slot vectors ([`Constant`]) that the runtime encodes lazily, at the level where they are used.
//!
//! The module holds the format ([`format`]), a deterministic text printer ([`print`]), a verifier
//! ([`verify`]), a cleartext slot-level simulator ([`simulate`]) and a compact binary container
//! ([`binary`]). See docs/plan-format.md for the field-by-field description and the versioning rules.

pub mod binary;
pub mod complex;
pub mod error;
pub mod format;
pub mod period;
pub mod print;
pub mod simulate;
pub mod verify;

pub use complex::C64;
pub use error::PlanError;
pub use format::*;
pub use simulate::{simulate, SimOutput};
pub use verify::verify;
