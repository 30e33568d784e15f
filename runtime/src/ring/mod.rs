//! The ring layer: Z_Q[X]/(X^N + 1) in RNS form. Moduli, primes, the NTT, RNS polynomials and their
//! arithmetic, basis conversion and automorphisms. Knows nothing of CKKS.

pub mod accumulate;
#[cfg(feature = "fast-alloc")]
mod allocator;
pub mod automorphism;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
pub mod basis;
pub mod harvey;
#[cfg(target_arch = "x86_64")]
pub mod ifma;
pub mod limbs;
pub mod modulus;
pub mod ntt;
pub mod poly;
pub mod primes;
pub mod scratch;

pub use basis::BasisConverter;
pub use modulus::{Modulus, ShoupConst};
pub use ntt::NttPlan;
pub use poly::{Form, RingContext, RnsPoly};

#[cfg(test)]
mod tests;
