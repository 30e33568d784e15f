//! Building blocks of the lowering from tensor ops to ciphertext ops.

pub mod activation;
pub mod builder;
pub mod conv;
pub mod hft;
pub mod layout;
pub mod linear;
pub mod poly;
