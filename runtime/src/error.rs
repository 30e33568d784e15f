//! The error type of fhec-runtime.

use fhec_ir::ckks_params::CkksParamsError;

/// Everything that can go wrong in the CKKS engine.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RuntimeError {
    #[error("invalid CKKS parameters: {0}")]
    Params(#[from] CkksParamsError),
    #[error("found only {found} of {wanted} NTT-friendly {bits}-bit primes for N = {n}; use fewer or larger primes")]
    NotEnoughPrimes {
        bits: u32,
        n: usize,
        wanted: usize,
        found: usize,
    },
    #[error(
        "no negacyclic NTT of size {n} exists modulo {q} (q must be prime, q = 1 mod 2N, N >= 16)"
    )]
    NttPlan { n: usize, q: u64 },
    #[error("{op}: operands are at different levels ({left} and {right}); drop_level the higher one first")]
    LevelMismatch {
        op: &'static str,
        left: usize,
        right: usize,
    },
    #[error("{op}: operands have different scales (2^{left_log2:.3} and 2^{right_log2:.3}); rescale or set_scale first")]
    ScaleMismatch {
        op: &'static str,
        left_log2: f64,
        right_log2: f64,
    },
    #[error("{op}: operands have different slot counts ({left} and {right})")]
    SlotMismatch {
        op: &'static str,
        left: usize,
        right: usize,
    },
    #[error(
        "{op}: the ciphertext is at level {level}, the operation needs at least level {needed}"
    )]
    LevelTooLow {
        op: &'static str,
        level: usize,
        needed: usize,
    },
    #[error(
        "{op}: level {level} is above the ciphertext's level {current}; levels can only be dropped"
    )]
    LevelTooHigh {
        op: &'static str,
        level: usize,
        current: usize,
    },
    #[error("{op}: no Galois key for {what}; generate evaluation keys with this rotation")]
    MissingGaloisKey { op: &'static str, what: String },
    /// A level-truncated switching key cannot switch a ciphertext above its own level.
    #[error(
        "{op}: the key for {what} was made for levels <= {key_level}, but the ciphertext is at level \
         {ct_level}; regenerate the keys for this plan (`fhec keygen`, a key max level >= {ct_level}) \
         or drop the ciphertext to level {key_level} first"
    )]
    KeyLevelTooLow {
        op: &'static str,
        what: String,
        key_level: usize,
        ct_level: usize,
    },
    #[error("{op}: ciphertext has {degree} + 1 polynomials; relinearise it first")]
    Degree { op: &'static str, degree: usize },
    #[error("encode: {got} values do not fit {slots} slots")]
    TooManyValues { got: usize, slots: usize },
    #[error("encode: slot count {slots} must be a power of two in 1..={max}")]
    SlotCount { slots: usize, max: usize },
    #[error("encode: scale 2^{log2:.3} is not usable (must be finite, >= 1, and leave the values below q)")]
    BadScale { log2: f64 },
    #[error("encode: value {value} at slot {index} is not finite")]
    NonFiniteValue { index: usize, value: f64 },
    #[error("the operand was made under other parameters (fingerprint {found:016x}, expected {expected:016x})")]
    ForeignOperand { expected: u64, found: u64 },
    #[error("decoding {kind}: not an fhec CKKS file (bad magic bytes)")]
    BadMagic { kind: &'static str },
    #[error("decoding {kind}: format version {found} is not supported (this build reads version {supported})")]
    UnsupportedVersion {
        kind: &'static str,
        found: u16,
        supported: u16,
    },
    #[error("decoding: expected a {expected}, found a {found}")]
    WrongKind {
        expected: &'static str,
        found: String,
    },
    #[error(
        "decoding {kind}: made under other CKKS parameters (fingerprint {found:016x}, these parameters \
         {expected:016x}); use the keys/ciphertexts of the same plan"
    )]
    ParamsMismatch {
        kind: &'static str,
        expected: u64,
        found: u64,
    },
    #[error("decoding {kind}: input is truncated at byte {offset} (needed {needed} more bytes)")]
    Truncated {
        kind: &'static str,
        offset: usize,
        needed: usize,
    },
    #[error("decoding {kind}: corrupt data at byte {offset}: {what}")]
    Corrupt {
        kind: &'static str,
        offset: usize,
        what: String,
    },
    #[error("the operating system's random source failed: {0}")]
    Random(String),
    #[error("internal invariant broken: {what}")]
    Internal { what: &'static str },
    #[error("{op}: {what}")]
    Unsupported {
        op: &'static str,
        what: &'static str,
    },
}
