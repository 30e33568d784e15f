//! The bootstrapping benchmark: wall time of `Bootstrapper::bootstrap` (median of `reps` runs after a
//! warm-up) inside rayon pools of the given thread counts, the mean precision in bits of the refreshed
//! values (uniform reals in [-1, 1]) against the inputs, and the peak resident set size.
//!
//! Memory is measured on what a server is: `bootstrap_split` generates the keys on the client side and
//! writes them one by one into a temporary directory with the encrypted input, then runs the server
//! side in a process of its own (`bootstrap_bench --serve DIR`, see `serve`), which loads only the
//! evaluation keys and the ciphertext and bootstraps; its VmHWM is `peak_rss_bytes`. The client's
//! secret key, key generation's temporaries and the allocator's freed-but-kept pages are in the other
//! process (`process_peak_rss_bytes`). `bootstrap_ours` (what `fhec bench bootstrap` calls) does that
//! when a `bootstrap_bench` executable sits beside the running one, else runs everything in one process
//! as before, and `memory_scope` says which figure the row holds.

use std::path::{Path, PathBuf};
use std::time::Instant;

use num_complex::Complex64;
use rand_core::RngCore;
use serde::{Deserialize, Serialize};

use crate::bootstrap::profile::ProfileEntry;
use crate::bootstrap::{
    generate_keys, precision_bits, worst_slot_precision_bits, BootstrapCircuit, BootstrapPreset,
    Bootstrapper,
};
use crate::ckks::sampling::os_seeded_rng;
use crate::ckks::{Ciphertext, Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};
use crate::error::RuntimeError;
use crate::exec::ExecError;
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
    /// The worst slot's precision, -log2 of the largest slot error, over every timed and warm-up output
    /// (`precision_bits` is the mean error's).
    #[serde(default)]
    pub min_precision_bits: f64,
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
    /// What `peak_rss_bytes` covers: `"server process"` (a process that loads only the bootstrapping
    /// keys and the input ciphertext, then bootstraps: keys plus working set plus the process's own few
    /// MiB) or `"one process"` (key generation, the client's keys and the bootstrap in one process, the
    /// only figure before session 4; empty in rows of other tools).
    #[serde(default)]
    pub memory_scope: String,
    /// Peak resident set size of the process that generated the keys (the client; in `"one process"`
    /// scope the same process as `peak_rss_bytes`).
    #[serde(default)]
    pub process_peak_rss_bytes: u64,
    /// Resident set size of the server process once its keys are loaded and its bootstrapper is built,
    /// before the first bootstrap (0 in `"one process"` scope).
    #[serde(default)]
    pub server_loaded_rss_bytes: u64,
    /// The server process's resident set size after each stage of its start and its runs (see
    /// `ServerReport::stage_rss_bytes`; empty in `"one process"` scope).
    #[serde(default)]
    pub server_stage_rss_bytes: Vec<(String, u64)>,
    /// Whether the server process ran with transparent huge pages off (`exec::memory`).
    #[serde(default)]
    pub server_transparent_huge_pages_off: bool,
}

/// `memory_scope` of a row measured in a separate server process.
pub const SERVER_PROCESS: &str = "server process";
/// `memory_scope` of a row measured with client and server in one process.
pub const ONE_PROCESS: &str = "one process";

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
    /// A second input (other uniform reals), for the paired bootstrap.
    x2: Vec<Complex64>,
    ct2: Ciphertext,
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
        let x = uniform_reals(slots)?;
        let ct = enc.encrypt(&encoder.encode_complex(&x, slots, 0, params.default_scale())?)?;
        let x2 = uniform_reals(slots)?;
        let ct2 = enc.encrypt(&encoder.encode_complex(&x2, slots, 0, params.default_scale())?)?;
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
            x2,
            ct2,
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

/// How to start the benchmark's server side: `program` then `args`, then `--serve DIR --preset NAME
/// --threads LIST --reps R`; it runs `serve` and prints its `ServerReport` as JSON on stdout.
#[derive(Clone, Debug)]
pub struct ServerCommand {
    pub program: PathBuf,
    pub args: Vec<String>,
}

impl ServerCommand {
    /// The `bootstrap_bench` executable beside the running one, if there is one.
    pub fn sibling_bootstrap_bench() -> Option<Self> {
        let exe = std::env::current_exe().ok()?;
        let program = exe.parent()?.join("bootstrap_bench");
        program.is_file().then_some(Self {
            program,
            args: Vec::new(),
        })
    }
}

/// Runs the benchmark for a preset (see `BootstrapPreset::named`). Key generation shows a progress bar
/// when `progress`. The server side runs in its own process (`bootstrap_split`) started by `server`
/// (default: a `bootstrap_bench` executable beside the running one; `fhec bench bootstrap` passes
/// itself), else, with no server command at all, in this process (`bootstrap_one_process`); see
/// `memory_scope`.
pub fn bootstrap_ours(
    preset_name: &str,
    threads: &[usize],
    reps: usize,
    allow: AllowInsecure,
    progress: bool,
    server: Option<ServerCommand>,
) -> Result<Vec<BootstrapRow>, RuntimeError> {
    let Some(server) = server.or_else(ServerCommand::sibling_bootstrap_bench) else {
        if progress {
            eprintln!(
                "no bootstrap_bench beside this executable: client and server share one process \
                 (peak_rss_bytes includes the client)"
            );
        }
        return bootstrap_one_process(preset_name, threads, reps, allow, progress);
    };
    bootstrap_split(preset_name, threads, reps, allow, progress, &server).map_err(|e| match e {
        ExecError::Runtime(e) => e,
        other => {
            // RuntimeError has no variant for files and processes; say what failed here.
            eprintln!("bootstrap benchmark: {other}");
            RuntimeError::Internal {
                what: "the bootstrap benchmark's server process failed (message above)",
            }
        }
    })
}

/// The benchmark with key generation, client and server in this process (`memory_scope` "one process").
pub fn bootstrap_one_process(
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
        ..
    } = Setup::new(preset_name, max_threads, allow, progress)?;
    let mut rows = Vec::new();
    for &t in threads {
        let mut times: Vec<(f64, f64, crate::bootstrap::PhaseTimes)> = Vec::new();
        let mut bits = Vec::new();
        let mut worst = f64::INFINITY;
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
                worst = worst.min(worst_slot_precision_bits(&got, &x));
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
            min_precision_bits: worst,
            peak_rss_bytes: peak_rss_bytes(),
            key_bytes,
            keygen_s,
            keygen_peak_rss_bytes,
            phase_ms: median
                .map(|m| m.2.iter().map(|(p, s)| (p.to_string(), s * 1e3)).collect())
                .unwrap_or_default(),
            memory_scope: ONE_PROCESS.into(),
            process_peak_rss_bytes: peak_rss_bytes(),
            server_loaded_rss_bytes: 0,
            server_stage_rss_bytes: Vec::new(),
            server_transparent_huge_pages_off: false,
        });
    }
    Ok(rows)
}

/// What the server process did for one thread count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ServerRun {
    pub threads: usize,
    /// Per timed run: wall and process-CPU milliseconds, and each phase's wall milliseconds.
    pub ms: Vec<f64>,
    pub cpu_ms: Vec<f64>,
    pub phase_ms: Vec<Vec<(String, f64)>>,
    /// Output files (in the exchange directory) of every run, warm-up included.
    pub outputs: Vec<String>,
}

/// The server process's report (its stdout, JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ServerReport {
    pub runs: Vec<ServerRun>,
    /// VmRSS with the keys loaded and the bootstrapper built, and VmHWM at the end.
    pub loaded_rss_bytes: u64,
    pub peak_rss_bytes: u64,
    /// VmRSS after each stage of the server's start and after each thread count's runs, in order
    /// (where the memory beyond the keys comes from).
    #[serde(default)]
    pub stage_rss_bytes: Vec<(String, u64)>,
    /// Bytes of the keys the server holds (`BootstrappingKeys::size_bytes`).
    #[serde(default)]
    pub key_bytes: u64,
    /// Whether the server ran with transparent huge pages off (`exec::memory`).
    #[serde(default)]
    pub transparent_huge_pages_off: bool,
}

const INPUT_FILE: &str = "input.ct";
const ENCAPSULATION_FILE: &str = "encapsulation.keys";
const KEY_PREFIX: &str = "key-";

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ExecError + '_ {
    move |e| ExecError::BadFile {
        file: path.display().to_string(),
        what: e.to_string(),
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ExecError> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

fn read_file(path: &Path) -> Result<Vec<u8>, ExecError> {
    std::fs::read(path).map_err(io_err(path))
}

/// The client side's state between writing the server's inputs and reading its outputs.
struct Client {
    params: Parameters,
    levels: usize,
    keygen_s: f64,
    key_bytes: u64,
    encoder: Encoder,
    dec: Decryptor,
    x: Vec<Complex64>,
}

/// Generates the keys (each written to `dir` as soon as it is made, then dropped: one CKKS file per
/// switching key, the encapsulation keys) and the encrypted input.
fn write_server_inputs(
    preset_name: &str,
    allow: AllowInsecure,
    progress: bool,
    dir: &Path,
) -> Result<Client, ExecError> {
    let preset = BootstrapPreset::named(preset_name)?;
    let params = Parameters::new(&preset.literal, allow)?;
    let circuit = BootstrapCircuit::new(&params, &preset.boot)?;
    let levels = circuit.output_level();
    let start = Instant::now();
    let mut keygen = KeyGenerator::new(&params)?;
    let pk = keygen.public_key();
    let mut key_bytes = 0u64;
    let mut failure: Option<ExecError> = None;
    let (to_sparse, from_sparse) = crate::bootstrap::keys::BootstrapKeyGenerator::new(&mut keygen)?
        .generate_streaming(
            &circuit.key_levels(),
            preset.boot.ephemeral_hamming_weight,
            preset.boot.ephemeral_prime_bits,
            progress,
            &mut |tag, key| {
                key_bytes += key.size_bytes() as u64;
                let mut one = crate::ckks::EvaluationKeys {
                    fingerprint: params.fingerprint(),
                    relin: None,
                    galois: std::collections::BTreeMap::new(),
                };
                let name = match tag {
                    Some(g) => {
                        one.galois.insert(g, key);
                        format!("{KEY_PREFIX}{g}")
                    }
                    None => {
                        one.relin = Some(key);
                        format!("{KEY_PREFIX}relin")
                    }
                };
                if let Err(e) = write_file(&dir.join(name), &one.to_bytes()) {
                    failure.get_or_insert(e);
                }
                Ok(())
            },
        )?;
    if let Some(e) = failure {
        return Err(e);
    }
    key_bytes += (from_sparse.size_bytes() + 4 * params.n() * 8) as u64;
    write_file(
        &dir.join(ENCAPSULATION_FILE),
        &crate::ckks::serial::encapsulation_keys_to_bytes(&params, &to_sparse, &from_sparse),
    )?;
    let keygen_s = start.elapsed().as_secs_f64();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk)?;
    let dec = Decryptor::new(keygen.into_secret_key())?;
    let slots = 1usize << preset.boot.log_slots;
    let x = uniform_reals(slots)?;
    let ct = enc.encrypt(&encoder.encode_complex(&x, slots, 0, params.default_scale())?)?;
    write_file(&dir.join(INPUT_FILE), &ct.to_bytes())?;
    Ok(Client {
        params,
        levels,
        keygen_s,
        key_bytes,
        encoder,
        dec,
        x,
    })
}

/// `slots` uniform reals in [-1, 1] from the CSPRNG.
fn uniform_reals(slots: usize) -> Result<Vec<Complex64>, RuntimeError> {
    let mut rng = os_seeded_rng()?;
    Ok((0..slots)
        .map(|_| {
            Complex64::new(
                (rng.next_u64() >> 11) as f64 / (1u64 << 52) as f64 - 1.0,
                0.0,
            )
        })
        .collect())
}

/// The server side, in the process that calls it: loads the evaluation keys and the input from `dir`
/// (written by the client side of `bootstrap_split`), then on each thread count bootstraps one warm-up
/// and `reps` timed runs (reps = 0: a single timed run), writing every output into `dir`.
pub fn serve(
    dir: &Path,
    preset_name: &str,
    threads: &[usize],
    reps: usize,
    allow: AllowInsecure,
) -> Result<ServerReport, ExecError> {
    // As `fhec run` does: resident memory then follows what the server uses (exec::memory).
    let thp_off = crate::exec::memory::disable_transparent_huge_pages();
    let mut stages = vec![("process start".to_string(), rss_bytes())];
    let preset = BootstrapPreset::named(preset_name)?;
    let params = Parameters::new(&preset.literal, allow)?;
    let circuit = BootstrapCircuit::new(&params, &preset.boot)?;
    stages.push(("parameters and circuit".into(), rss_bytes()));
    let mut eval = crate::ckks::EvaluationKeys {
        fingerprint: params.fingerprint(),
        relin: None,
        galois: std::collections::BTreeMap::new(),
    };
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(KEY_PREFIX))
        })
        .collect();
    names.sort();
    // One key file at a time: its bytes are freed before the next is read.
    for path in names {
        let one = crate::ckks::EvaluationKeys::from_bytes(&params, &read_file(&path)?)?;
        if let Some(k) = one.relin {
            eval.relin = Some(k);
        }
        eval.galois.extend(one.galois);
    }
    let (to_sparse, from_sparse) = crate::ckks::serial::encapsulation_keys_from_bytes(
        &params,
        &read_file(&dir.join(ENCAPSULATION_FILE))?,
    )?;
    let keys = crate::bootstrap::BootstrappingKeys {
        eval,
        to_sparse,
        from_sparse,
    };
    let key_bytes = keys.size_bytes(&params) as u64;
    stages.push(("keys read".into(), rss_bytes()));
    stages.push(("keys read: file-backed".into(), status_bytes("RssFile:")));
    let boot = Bootstrapper::new(circuit, keys)?;
    stages.push(("bootstrapper built".into(), rss_bytes()));
    let ct = Ciphertext::from_bytes(&params, &read_file(&dir.join(INPUT_FILE))?)?;
    let loaded_rss_bytes = rss_bytes();
    stages.push(("input read".into(), loaded_rss_bytes));
    // The process's peak so far (the load), then each thread count's own peak (VmHWM reset before it,
    // where Linux allows; else the process's peak up to then).
    let mut peak = peak_rss_bytes();
    stages.push(("peak while loading".into(), peak));
    let mut runs = Vec::new();
    for &t in threads {
        reset_peak_rss();
        let mut run = ServerRun {
            threads: t,
            ms: Vec::new(),
            cpu_ms: Vec::new(),
            phase_ms: Vec::new(),
            outputs: Vec::new(),
        };
        pool(t)?.install(|| -> Result<(), ExecError> {
            let warmups = usize::from(reps > 0);
            for rep in 0..warmups + reps.max(1) {
                let start = Instant::now();
                let cpu_start = cpu_time::ProcessTime::try_now().ok();
                let (out, phases) = boot.bootstrap_timed(&ct)?;
                let ms = start.elapsed().as_secs_f64() * 1e3;
                let cpu_ms = cpu_start.map_or(f64::NAN, |c| c.elapsed().as_secs_f64() * 1e3);
                let name = format!("out-{t}-{rep}.ct");
                write_file(&dir.join(&name), &out.to_bytes())?;
                run.outputs.push(name);
                if rep >= warmups {
                    run.ms.push(ms);
                    run.cpu_ms.push(cpu_ms);
                    run.phase_ms.push(
                        phases
                            .iter()
                            .map(|(p, s)| (p.to_string(), s * 1e3))
                            .collect(),
                    );
                }
            }
            Ok(())
        })?;
        runs.push(run);
        stages.push((format!("after the runs on {t} thread(s)"), rss_bytes()));
        let run_peak = peak_rss_bytes();
        stages.push((format!("peak during the runs on {t} thread(s)"), run_peak));
        peak = peak.max(run_peak);
    }
    Ok(ServerReport {
        runs,
        loaded_rss_bytes,
        peak_rss_bytes: peak,
        stage_rss_bytes: stages,
        key_bytes,
        transparent_huge_pages_off: thp_off,
    })
}

/// The rows from the server's report: the median run's times, the precision of every output
/// (decrypted here, on the client side) and the server's memory.
fn rows_from_report(
    client: &Client,
    report: &ServerReport,
    dir: &Path,
    client_peak: u64,
) -> Result<Vec<BootstrapRow>, ExecError> {
    let mut rows = Vec::new();
    for run in &report.runs {
        let mut bits = Vec::new();
        let mut worst = f64::INFINITY;
        for name in &run.outputs {
            let out = Ciphertext::from_bytes(&client.params, &read_file(&dir.join(name))?)?;
            let got = client.encoder.decode_complex(&client.dec.decrypt(&out)?)?;
            bits.push(precision_bits(&got, &client.x));
            worst = worst.min(worst_slot_precision_bits(&got, &client.x));
        }
        let mut order: Vec<usize> = (0..run.ms.len()).collect();
        order.sort_by(|&a, &b| run.ms[a].total_cmp(&run.ms[b]));
        let median = order.get(order.len() / 2).copied();
        rows.push(BootstrapRow {
            op: "bootstrap".into(),
            log_n: client.params.log_n(),
            levels: client.levels,
            threads: run.threads,
            ours_ms: median.map(|m| run.ms[m]),
            ours_cpu_ms: median.map(|m| run.cpu_ms[m]).filter(|c| c.is_finite()),
            openfhe_ms: None,
            openfhe_cpu_ms: None,
            ratio: None,
            precision_bits: bits.iter().sum::<f64>() / bits.len().max(1) as f64,
            min_precision_bits: worst,
            peak_rss_bytes: report.peak_rss_bytes,
            key_bytes: client.key_bytes,
            keygen_s: client.keygen_s,
            keygen_peak_rss_bytes: client_peak,
            phase_ms: median
                .and_then(|m| run.phase_ms.get(m).cloned())
                .unwrap_or_default(),
            memory_scope: SERVER_PROCESS.into(),
            process_peak_rss_bytes: client_peak,
            server_loaded_rss_bytes: report.loaded_rss_bytes,
            server_stage_rss_bytes: report.stage_rss_bytes.clone(),
            server_transparent_huge_pages_off: report.transparent_huge_pages_off,
        });
    }
    Ok(rows)
}

/// A fresh exchange directory under the system's temporary directory (removed on drop).
struct ExchangeDir(PathBuf);

impl ExchangeDir {
    fn new() -> Result<Self, ExecError> {
        let mut rng = os_seeded_rng()?;
        let dir = std::env::temp_dir().join(format!(
            "fhec-bootstrap-bench-{}-{:016x}",
            std::process::id(),
            rng.next_u64()
        ));
        std::fs::create_dir(&dir).map_err(io_err(&dir))?;
        Ok(Self(dir))
    }
}

impl Drop for ExchangeDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The benchmark with the server side in its own process, started by `server` (see `ServerCommand`).
/// `peak_rss_bytes` of the rows is that process's peak.
pub fn bootstrap_split(
    preset_name: &str,
    threads: &[usize],
    reps: usize,
    allow: AllowInsecure,
    progress: bool,
    server: &ServerCommand,
) -> Result<Vec<BootstrapRow>, ExecError> {
    let dir = ExchangeDir::new()?;
    let client = write_server_inputs(preset_name, allow, progress, &dir.0)?;
    let client_peak = peak_rss_bytes();
    let list: Vec<String> = threads.iter().map(usize::to_string).collect();
    let output = std::process::Command::new(&server.program)
        .args(&server.args)
        .arg("--serve")
        .arg(&dir.0)
        .args([
            "--preset",
            preset_name,
            "--threads",
            &list.join(","),
            "--reps",
        ])
        .arg(reps.to_string())
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(io_err(&server.program))?;
    let server_name = server.program.display().to_string();
    if !output.status.success() {
        return Err(ExecError::BadFile {
            file: server_name,
            what: format!("the server process failed ({})", output.status),
        });
    }
    let report: ServerReport =
        serde_json::from_slice(&output.stdout).map_err(|e| ExecError::BadFile {
            file: server_name,
            what: format!("its report is not the expected JSON: {e}"),
        })?;
    rows_from_report(&client, &report, &dir.0, client_peak)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may unwrap

    use super::*;
    use crate::bootstrap::params::TEST_INSECURE_BOOT_N11;

    /// The pair benchmark times both sides `reps` times and decrypts all four outputs (two per side) to
    /// real bootstraps of their own inputs (20 bits mean, the bar of the other bootstrapping tests);
    /// a sparse preset, which cannot pair, is refused.
    #[test]
    fn pair_benchmark_times_both_sides_and_checks_all_outputs() {
        let ab = pair_ab(
            TEST_INSECURE_BOOT_N11,
            1,
            1,
            AllowInsecure::YesForTestsOnly,
            false,
        )
        .unwrap();
        assert_eq!(ab.sides.len(), 2);
        assert!(ab.sides.iter().all(|s| s.runs == 1 && s.wall_ms > 0.0));
        assert_eq!(ab.precision.len(), 4);
        for (side, out, mean, worst) in &ab.precision {
            assert!(*mean >= 20.0, "{side} {out}: {mean:.2} bits");
            assert!(worst < mean, "{side} {out}");
        }
        let phases: Vec<&str> = ab.pair_phases.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            phases,
            [
                "mod_raise",
                "coeffs_to_slots",
                "eval_mod_real",
                "eval_mod_imag",
                "slots_to_coeffs"
            ]
        );
        let sparse = pair_ab(
            crate::bootstrap::params::TEST_INSECURE_BOOT_N11_SPARSE,
            1,
            1,
            AllowInsecure::YesForTestsOnly,
            false,
        );
        assert!(matches!(sparse, Err(RuntimeError::Unsupported { .. })));
    }

    /// The split benchmark's exchange: keys written one by one, read back by the server side, its
    /// outputs decrypted on the client side to a real bootstrap (20 bits, the bar of the other
    /// bootstrapping tests), with the server's memory figures filled in. (`serve` is called in this
    /// process here; the benchmark runs it in its own.)
    #[test]
    fn split_benchmark_exchanges_keys_and_outputs() {
        let dir = ExchangeDir::new().unwrap();
        let allow = AllowInsecure::YesForTestsOnly;
        let client = write_server_inputs(TEST_INSECURE_BOOT_N11, allow, false, &dir.0).unwrap();
        let report = serve(&dir.0, TEST_INSECURE_BOOT_N11, &[1], 1, allow).unwrap();
        assert_eq!(report.runs.len(), 1);
        assert_eq!(
            report.runs[0].outputs.len(),
            2,
            "one warm-up and one timed run"
        );
        assert!(report.loaded_rss_bytes > 0 && report.peak_rss_bytes >= report.loaded_rss_bytes);
        let rows = rows_from_report(&client, &report, &dir.0, peak_rss_bytes()).unwrap();
        assert_eq!(rows[0].memory_scope, SERVER_PROCESS);
        assert!(
            rows[0].precision_bits >= 20.0,
            "{} bits",
            rows[0].precision_bits
        );
        assert!(rows[0].ours_ms.is_some());
        let path = dir.0.clone();
        drop(dir);
        assert!(!path.exists(), "the exchange directory is removed");
    }
}

/// One side of `evalmod_trace_ab`: median wall and process-CPU milliseconds of its repetitions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AbSide {
    pub name: String,
    pub wall_ms: f64,
    pub cpu_ms: f64,
    pub runs: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// EvalMod with its doublings multiplied (input at q_l, session 8) against relabelled (input at 2 q_l,
/// session 9), and the session 8 trace against the session 7 chain, in one process, alternating
/// (old, new, old, new, ...) `reps` times on the same messages and keys, in a pool of `threads`:
/// `EvalModPoly::eval` on the messages encrypted at EvalMod's input level at both scales, and (sparse
/// presets) the rotation chain `Evaluator::rotate` + add against `trace_extended` at the top level.
/// It needs only the relinearisation key and the trace's rotation keys (about 1.3 GiB at N = 2^16 for
/// 2^9 slots), so it runs without the bootstrapping key set; alternating the sides in one process
/// makes their ratio robust to the load of a shared machine. Also returns the largest difference
/// between the sides' decrypted outputs (EvalMod, trace), which must be within the noise.
pub fn evalmod_trace_ab(
    preset_name: &str,
    threads: usize,
    reps: usize,
    allow: AllowInsecure,
) -> Result<(Vec<AbSide>, f64, f64), RuntimeError> {
    let preset = BootstrapPreset::named(preset_name)?;
    let params = Parameters::new(&preset.literal, allow)?;
    let circuit = BootstrapCircuit::new(&params, &preset.boot)?;
    let trace = circuit.trace_rotations();
    let mut keygen = KeyGenerator::new(&params)?;
    let pk = keygen.public_key();
    let keys = pool(threads)?.install(|| keygen.evaluation_keys(&trace, false));
    let eval = crate::ckks::Evaluator::new(&params, keys)?;
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk)?;
    let dec = Decryptor::new(keygen.into_secret_key())?;
    let slots = params.max_slots();
    let u = uniform_reals(slots)?;
    let evalmod_level = params.max_level() - preset.boot.c2s_levels;
    let x = enc.encrypt(&encoder.encode_complex(
        &u,
        slots,
        evalmod_level,
        params.q()[evalmod_level] as f64,
    )?)?;
    // The same messages at 2 q_l, as the bootstrap now delivers them: EvalMod's doublings relabelled.
    let x2 = enc.encrypt(&encoder.encode_complex(
        &u,
        slots,
        evalmod_level,
        2.0 * params.q()[evalmod_level] as f64,
    )?)?;
    let top = params.max_level();
    let t = enc.encrypt(&encoder.encode_complex(&u, slots, top, params.default_scale())?)?;
    let evalmod = circuit.evalmod();
    let chain = |ct: &Ciphertext| -> Result<Ciphertext, RuntimeError> {
        let mut acc = ct.clone();
        for &k in &trace {
            let r = eval.rotate(&acc, k)?;
            eval.add_assign(&mut acc, &r)?;
        }
        Ok(acc)
    };
    let pool = pool(threads)?;
    let timed = |f: &(dyn Fn() -> Result<Ciphertext, RuntimeError> + Sync)| {
        pool.install(|| -> Result<(f64, f64, Ciphertext), RuntimeError> {
            let cpu = cpu_time::ProcessTime::try_now().ok();
            let start = Instant::now();
            let out = f()?;
            let wall = start.elapsed().as_secs_f64() * 1e3;
            let cpu = cpu.map_or(0.0, |c| c.elapsed().as_secs_f64() * 1e3);
            Ok((wall, cpu, out))
        })
    };
    let names = [
        "EvalMod (session 8: doublings multiplied, input at q_l)",
        "EvalMod (session 9: doublings relabelled, input at 2 q_l)",
        "trace (session 7 chain)",
        "trace (session 8, extended)",
    ];
    let mut samples: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); 4];
    let mut outputs: Vec<Option<Ciphertext>> = vec![None, None, None, None];
    // One warm-up round, then `reps` timed ones.
    for rep in 0..=reps {
        for side in 0..4 {
            if side >= 2 && trace.is_empty() {
                continue;
            }
            let (wall, cpu, out) = match side {
                0 => timed(&|| evalmod.eval(&eval, &x))?,
                1 => timed(&|| evalmod.eval(&eval, &x2))?,
                2 => timed(&|| chain(&t))?,
                _ => timed(&|| crate::bootstrap::trace_extended(&eval, &trace, t.clone()))?,
            };
            if rep > 0 {
                samples[side].0.push(wall);
                samples[side].1.push(cpu);
            }
            outputs[side] = Some(out);
        }
    }
    let decode = |c: &Option<Ciphertext>| -> Result<Vec<Complex64>, RuntimeError> {
        match c {
            Some(c) => encoder.decode_complex(&dec.decrypt(c)?),
            None => Ok(Vec::new()),
        }
    };
    let diff = |a: &Option<Ciphertext>, b: &Option<Ciphertext>| -> Result<f64, RuntimeError> {
        let (a, b) = (decode(a)?, decode(b)?);
        Ok(a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).norm())
            .fold(0.0, f64::max))
    };
    let evalmod_diff = diff(&outputs[0], &outputs[1])?;
    let trace_diff = diff(&outputs[2], &outputs[3])?;
    // Each side against the f64 reference (EvalMod: `eval_plain`; trace: sum_j u[s + n j]).
    let n = 1usize << preset.boot.log_slots;
    let gap = slots / n;
    let reference: [Vec<f64>; 2] = [
        u.iter().map(|z| evalmod.eval_plain(z.re)).collect(),
        (0..slots)
            .map(|s| (0..gap).map(|j| u[(s + n * j) % slots].re).sum())
            .collect(),
    ];
    for (side, out) in outputs.iter().enumerate() {
        if out.is_none() {
            continue;
        }
        let got = decode(out)?;
        let worst = got
            .iter()
            .zip(&reference[side / 2])
            .map(|(g, w)| (g.re - w).abs())
            .fold(0.0, f64::max);
        eprintln!("{}: largest error against f64 {worst:.3e}", names[side]);
    }
    let sides = samples
        .into_iter()
        .zip(names)
        .filter(|((w, _), _)| !w.is_empty())
        .map(|((w, c), name)| AbSide {
            name: name.to_string(),
            runs: w.len(),
            wall_ms: median(w),
            cpu_ms: median(c),
        })
        .collect();
    Ok((sides, evalmod_diff, trace_diff))
}

/// What `pair_ab` measured: the sides' medians, the precision of each output (side, output, mean bits,
/// worst-slot bits), the phase times of one more pair and one more single, the peak RSS of a warm-up round of each side
/// (0 where the peak cannot be reset) and the pair's extra stored diagonals.
#[derive(Debug)]
pub struct PairAb {
    pub sides: Vec<AbSide>,
    pub precision: Vec<(&'static str, &'static str, f64, f64)>,
    pub pair_phases: crate::bootstrap::PhaseTimes,
    pub single_phases: crate::bootstrap::PhaseTimes,
    pub peak_singles: u64,
    pub peak_pair: u64,
    pub pair_diagonal_bytes: usize,
}

/// The paired bootstrap (`bootstrap_pair_with`) against two single bootstraps of the same two
/// ciphertexts (uniform reals in [-1, 1] at level 0), in one process, alternating (singles, pair, ...)
/// after one warm-up round of each, `reps` times in a pool of `threads`; wall and process CPU per side
/// (a side is two refreshed ciphertexts either way). `reps` must be at least 1 for the precision.
pub fn pair_ab(
    preset_name: &str,
    threads: usize,
    reps: usize,
    allow: AllowInsecure,
    progress: bool,
) -> Result<PairAb, RuntimeError> {
    let s = Setup::new(preset_name, threads, allow, progress)?;
    let circuit = s.boot.circuit().clone();
    if !circuit.can_pair() {
        return Err(RuntimeError::Unsupported {
            op: "pair benchmark",
            what: "the preset's circuit cannot pair (sparse or complex slots)",
        });
    }
    let pool = pool(threads)?;
    let singles = || -> Result<(Ciphertext, Ciphertext), RuntimeError> {
        Ok((
            s.boot.bootstrap_with(&circuit, &s.ct)?,
            s.boot.bootstrap_with(&circuit, &s.ct2)?,
        ))
    };
    let pair = || s.boot.bootstrap_pair_with(&circuit, &s.ct, &s.ct2);
    let timed = |f: &(dyn Fn() -> Result<(Ciphertext, Ciphertext), RuntimeError> + Sync)| {
        pool.install(
            || -> Result<(f64, f64, (Ciphertext, Ciphertext)), RuntimeError> {
                let cpu = cpu_time::ProcessTime::try_now().ok();
                let start = Instant::now();
                let out = f()?;
                let wall = start.elapsed().as_secs_f64() * 1e3;
                let cpu = cpu.map_or(0.0, |c| c.elapsed().as_secs_f64() * 1e3);
                Ok((wall, cpu, out))
            },
        )
    };
    let mut peaks = [0u64; 2];
    let mut samples: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); 2];
    let mut outputs: Vec<Option<(Ciphertext, Ciphertext)>> = vec![None, None];
    for rep in 0..=reps {
        for side in 0..2 {
            let reset = rep == 0 && reset_peak_rss();
            let (wall, cpu, out) = if side == 0 {
                timed(&singles)?
            } else {
                timed(&pair)?
            };
            if reset {
                peaks[side] = peak_rss_bytes();
            }
            // The warm-up round keeps no output, so that each side's peak holds its own work only.
            if rep > 0 {
                samples[side].0.push(wall);
                samples[side].1.push(cpu);
                outputs[side] = Some(out);
            }
        }
    }
    let mut precision = Vec::new();
    let names = ["two single bootstraps", "one paired bootstrap"];
    for (side, out) in outputs.iter().enumerate() {
        if let Some((a, b)) = out {
            for (label, ct, want) in [("a", a, &s.x), ("b", b, &s.x2)] {
                let got = s.encoder.decode_complex(&s.dec.decrypt(ct)?)?;
                precision.push((
                    names[side],
                    label,
                    precision_bits(&got, want),
                    worst_slot_precision_bits(&got, want),
                ));
            }
        }
    }
    let (_, _, pair_phases) = pool.install(|| s.boot.bootstrap_pair_timed(&s.ct, &s.ct2))?;
    let (_, single_phases) = pool.install(|| s.boot.bootstrap_timed(&s.ct))?;
    let sides = samples
        .into_iter()
        .zip(names)
        .map(|((w, c), name)| AbSide {
            name: name.to_string(),
            runs: w.len(),
            wall_ms: median(w),
            cpu_ms: median(c),
        })
        .collect();
    Ok(PairAb {
        sides,
        precision,
        pair_phases,
        single_phases,
        peak_singles: peaks[0],
        peak_pair: peaks[1],
        pair_diagonal_bytes: circuit.pair_diagonal_bytes(),
    })
}
