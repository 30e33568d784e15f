//! The bootstrapping benchmark: wall time of `Bootstrapper::bootstrap` (median of `reps` runs after a
//! warm-up) inside rayon pools of the given thread counts, the mean precision in bits of the refreshed
//! values (uniform reals in [-1, 1]) against the inputs, and the process's peak resident set size.

use std::time::Instant;

use num_complex::Complex64;
use rand_core::RngCore;
use serde::{Deserialize, Serialize};

use crate::bootstrap::profile::ProfileEntry;
use crate::bootstrap::{
    generate_keys, precision_bits, BootstrapCircuit, BootstrapPreset, Bootstrapper,
};
use crate::ckks::sampling::os_seeded_rng;
use crate::ckks::{Ciphertext, Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};
use crate::error::RuntimeError;
use fhec_ir::ckks_params::AllowInsecure;

/// One row, as in the CKKS benchmark (`op` = "bootstrap"; `levels` = levels left after a bootstrap) plus
/// the precision and the memory figure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BootstrapRow {
    pub op: String,
    pub log_n: u32,
    pub levels: usize,
    pub threads: usize,
    #[serde(default)]
    pub ours_ms: Option<f64>,
    /// Process CPU time of the median run (all threads): on a machine shared with other work it estimates
    /// the unloaded single-thread time better than the wall time does.
    #[serde(default)]
    pub ours_cpu_ms: Option<f64>,
    #[serde(default)]
    pub openfhe_ms: Option<f64>,
    /// OpenFHE's process CPU time of its median call (from its script; copied into our rows).
    #[serde(default)]
    pub openfhe_cpu_ms: Option<f64>,
    #[serde(default)]
    pub ratio: Option<f64>,
    // Defaults so that rows from other tools (OpenFHE's script) that lack a field still parse.
    #[serde(default)]
    pub precision_bits: f64,
    #[serde(default)]
    pub peak_rss_bytes: u64,
    /// Bytes of the bootstrapping keys (rotations, conjugation, relinearisation, encapsulation).
    #[serde(default)]
    pub key_bytes: u64,
    #[serde(default)]
    pub keygen_s: f64,
    /// Peak resident set size right after key generation (keys plus the client's state), to tell the
    /// keys' share of `peak_rss_bytes` from the bootstrap's working set.
    #[serde(default)]
    pub keygen_peak_rss_bytes: u64,
    /// Wall time of each phase in the median run, in milliseconds.
    #[serde(default)]
    pub phase_ms: Vec<(String, f64)>,
}

/// A field of /proc/self/status in bytes (Linux), 0 where unavailable.
fn status_bytes(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

/// Peak resident set size of this process (Linux VmHWM), 0 where unavailable.
pub fn peak_rss_bytes() -> u64 {
    status_bytes("VmHWM:")
}

/// Current resident set size (Linux VmRSS), 0 where unavailable.
pub fn rss_bytes() -> u64 {
    status_bytes("VmRSS:")
}

/// Resets the peak resident set size to the current one (Linux `clear_refs` 5); false where unsupported.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Where the memory of a profiled bootstrap goes, in bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryReport {
    /// The bootstrapping keys as counted by `BootstrappingKeys::size_bytes`.
    pub keys: u64,
    /// The plans' stored diagonals (subring coefficients, 16 bytes per slot).
    pub diagonals: u64,
    /// Peak during key generation (keys, the client's secret and public keys, key-generation temporaries).
    pub keygen_peak: u64,
    /// Resident right before the bootstrap (keys, plans, the client's decryptor, freed-but-kept memory).
    pub before_bootstrap: u64,
    /// Peak during the bootstrap alone (0 where the peak could not be reset).
    pub bootstrap_peak: u64,
}

fn pool(threads: usize) -> Result<rayon::ThreadPool, RuntimeError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|_| RuntimeError::Internal {
            what: "could not build the rayon thread pool for the benchmark",
        })
}

/// Keys, a bootstrapper and one encrypted input of uniform reals in [-1, 1] at level 0.
struct Setup {
    params: Parameters,
    levels: usize,
    keygen_s: f64,
    keygen_peak_rss_bytes: u64,
    key_bytes: u64,
    boot: Bootstrapper,
    encoder: Encoder,
    dec: Decryptor,
    x: Vec<Complex64>,
    ct: Ciphertext,
}

impl Setup {
    fn new(
        preset_name: &str,
        threads: usize,
        allow: AllowInsecure,
        progress: bool,
    ) -> Result<Self, RuntimeError> {
        let preset = BootstrapPreset::named(preset_name)?;
        let params = Parameters::new(&preset.literal, allow)?;
        let circuit = BootstrapCircuit::new(&params, &preset.boot)?;
        let levels = circuit.output_level();
        let start = Instant::now();
        let mut keygen = KeyGenerator::new(&params)?;
        let pk = keygen.public_key();
        let keys =
            pool(threads)?.install(|| generate_keys(&circuit, &mut keygen, &[], progress))?;
        let keygen_s = start.elapsed().as_secs_f64();
        let keygen_peak_rss_bytes = peak_rss_bytes();
        let key_bytes = keys.size_bytes(&params) as u64;
        let boot = Bootstrapper::new(circuit, keys)?;
        let encoder = Encoder::new(&params);
        let mut enc = Encryptor::new(&params, pk)?;
        let dec = Decryptor::new(keygen.into_secret_key())?;
        let slots = 1usize << preset.boot.log_slots;
        let mut rng = os_seeded_rng()?;
        let x: Vec<Complex64> = (0..slots)
            .map(|_| {
                Complex64::new(
                    (rng.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0,
                    0.0,
                )
            })
            .collect();
        let ct = enc.encrypt(&encoder.encode_complex(&x, slots, 0, params.default_scale())?)?;
        Ok(Self {
            params,
            levels,
            keygen_s,
            keygen_peak_rss_bytes,
            key_bytes,
            boot,
            encoder,
            dec,
            x,
            ct,
        })
    }
}

/// One profiled bootstrap on `threads` threads: the phase times, the per-operation profile and the
/// precision in bits.
pub fn bootstrap_profile(
    preset_name: &str,
    threads: usize,
    allow: AllowInsecure,
    progress: bool,
) -> Result<
    (
        crate::bootstrap::PhaseTimes,
        Vec<ProfileEntry>,
        f64,
        MemoryReport,
    ),
    RuntimeError,
> {
    let s = Setup::new(preset_name, threads, allow, progress)?;
    let before_bootstrap = rss_bytes();
    let reset = reset_peak_rss();
    let (out, phases, entries) = pool(threads)?.install(|| s.boot.bootstrap_profiled(&s.ct))?;
    let memory = MemoryReport {
        keys: s.key_bytes,
        diagonals: s.boot.circuit().diagonal_bytes() as u64,
        keygen_peak: s.keygen_peak_rss_bytes,
        before_bootstrap,
        bootstrap_peak: if reset { peak_rss_bytes() } else { 0 },
    };
    let got = s.encoder.decode_complex(&s.dec.decrypt(&out)?)?;
    Ok((phases, entries, precision_bits(&got, &s.x), memory))
}

/// Runs the benchmark for a preset (see `BootstrapPreset::named`). Key generation shows a progress bar
/// when `progress`.
pub fn bootstrap_ours(
    preset_name: &str,
    threads: &[usize],
    reps: usize,
    allow: AllowInsecure,
    progress: bool,
) -> Result<Vec<BootstrapRow>, RuntimeError> {
    let max_threads = threads.iter().copied().max().unwrap_or(1);
    let Setup {
        params,
        levels,
        keygen_s,
        keygen_peak_rss_bytes,
        key_bytes,
        boot,
        encoder,
        dec,
        x,
        ct,
    } = Setup::new(preset_name, max_threads, allow, progress)?;
    let mut rows = Vec::new();
    for &t in threads {
        let mut times: Vec<(f64, f64, crate::bootstrap::PhaseTimes)> = Vec::new();
        let mut bits = Vec::new();
        pool(t)?.install(|| -> Result<(), RuntimeError> {
            // One warm-up run, then `reps` timed ones (reps = 0: a single timed run).
            let warmups = usize::from(reps > 0);
            for rep in 0..warmups + reps.max(1) {
                let start = Instant::now();
                let cpu_start = cpu_time::ProcessTime::try_now().ok();
                let (out, phases) = boot.bootstrap_timed(&ct)?;
                let ms = start.elapsed().as_secs_f64() * 1e3;
                let cpu_ms = cpu_start.map_or(f64::NAN, |c| c.elapsed().as_secs_f64() * 1e3);
                let got = encoder.decode_complex(&dec.decrypt(&out)?)?;
                bits.push(precision_bits(&got, &x));
                if rep >= warmups {
                    times.push((ms, cpu_ms, phases));
                }
            }
            Ok(())
        })?;
        times.sort_by(|a, b| a.0.total_cmp(&b.0));
        let median = times.get(times.len() / 2);
        rows.push(BootstrapRow {
            op: "bootstrap".into(),
            log_n: params.log_n(),
            levels,
            threads: t,
            ours_ms: median.map(|m| m.0),
            ours_cpu_ms: median.map(|m| m.1).filter(|c| c.is_finite()),
            openfhe_ms: None,
            openfhe_cpu_ms: None,
            ratio: None,
            precision_bits: bits.iter().sum::<f64>() / bits.len().max(1) as f64,
            peak_rss_bytes: peak_rss_bytes(),
            key_bytes,
            keygen_s,
            keygen_peak_rss_bytes,
            phase_ms: median
                .map(|m| m.2.iter().map(|(p, s)| (p.to_string(), s * 1e3)).collect())
                .unwrap_or_default(),
        });
    }
    Ok(rows)
}
