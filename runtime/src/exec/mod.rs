//! The plan executor and its client side (see docs/runtime.md).
//!
//! - [`executor`]: the server. [`PlanExecutor`] runs a compiled plan's instructions on ciphertexts with
//!   `EvaluationKeys` only, checking every value's level and scale against the plan.
//! - [`client`]: the drone. Key generation for exactly the keys a plan needs, input packing and
//!   encryption with the public key, decryption of outputs and block markers with the secret key.
//! - [`files`]: key and ciphertext files bound to the plan's fingerprint and key set; the evaluation
//!   keys indexed so that the server reads each key when it first needs it.
//! - `keywindow`: key liveness, the plan's rotation keys held between first and last use.
//! - [`synthetic`]: a plan of independent ciphertext chains for tests and the schedule benchmark.

pub mod bootstraps;
pub mod client;
mod dataflow;
pub mod error;
pub mod executor;
pub mod files;
mod fusion;
mod keywindow;
pub mod memory;
pub mod progress;
pub mod synthetic;

pub use client::{
    bootstrap_circuit, bootstrap_declaration, bootstrap_key_levels, bootstrap_preset_of,
    circuit_key_levels, encrypt_inputs, generate_keys, generate_keys_with, held_key_bytes,
    key_counts, key_memory, key_memory_with, key_window_loads, key_window_loads_with,
    plan_circuit_key_levels, CircuitKeyLevels, ClientKeys, EncapsulationKeys, KeyCounts, KeyMemory,
    PlanDecryptor, PlanKeys, WindowLoads,
};
pub use error::ExecError;
pub use executor::{
    ExecOptions, ExecOutput, ExecStats, OpSeconds, PeakSnapshot, PlanExecutor, Schedule,
};
pub use progress::{progress_bar, ProgressBar};
