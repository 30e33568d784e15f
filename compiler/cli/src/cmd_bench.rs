//! `fhec bench ckks [--json]` and `fhec bench bootstrap [--json]`: our CKKS engine and OpenFHE timed in
//! one run, on the same operations and parameters, with the ratio ours / OpenFHE per row.
//!
//! Our side is `fhec_runtime::bench` (leveled ops) and `fhec_runtime::bootstrap::bench`; OpenFHE's side
//! is the Python scripts in `bench/openfhe/` (their output contract is in bench/README.md), run with the
//! virtual environment that `bench/openfhe/setup.sh` makes. Benchmarks are not tests: nothing here is
//! asserted, the figures are medians on a shared machine and the ratios are what to read.

use std::path::{Path, PathBuf};
use std::process::Command;

use fhec_ir::ckks_params::AllowInsecure;
use fhec_runtime::bench::{
    ckks_ours, keygen_times, level_ops, level_table, merge_openfhe, BenchConfig, BenchRow,
    LevelBenchConfig,
};
use fhec_runtime::bootstrap::bench::{bootstrap_ours, serve, BootstrapRow, ServerCommand};
use fhec_runtime::bootstrap::params::BOOT_N16;
use fhec_runtime::bootstrap::BootstrapPreset;

use crate::error::CliError;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    /// Leveled CKKS ops: encode, encrypt, mul_relin_rescale, rotate, rotate_hoisted16.
    Ckks(CkksArgs),
    /// Bootstrapping: time, precision and peak memory.
    Bootstrap(BootstrapArgs),
    /// Key generation for a plan (what `fhec keygen` computes), without writing files.
    Keygen(KeygenArgs),
    /// The server side of `bench bootstrap`, started by it in a process of its own so that the peak
    /// memory measured is a server's (evaluation keys and one ciphertext, no client state).
    #[command(hide = true)]
    BootstrapServe(ServeArgs),
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// The exchange folder the client side wrote (evaluation keys, the encrypted input).
    #[arg(long)]
    serve: PathBuf,
    #[arg(long)]
    preset: String,
    #[arg(long, value_delimiter = ',')]
    threads: Vec<usize>,
    #[arg(long)]
    reps: usize,
    /// Accept a TEST_INSECURE_* preset (`bench bootstrap` passes it on when it was given it).
    #[arg(long)]
    allow_insecure: bool,
}

/// Options both benchmarks share.
#[derive(Debug, clap::Args)]
struct Common {
    /// Our rayon thread counts, comma-separated (OpenFHE always runs on one thread).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Timed runs per figure, after one warm-up; the median is reported.
    #[arg(long)]
    reps: Option<usize>,
    /// Time only our engine (no OpenFHE, no ratios).
    #[arg(long)]
    no_openfhe: bool,
    /// The folder holding `openfhe/` and `.venv-openfhe/` (default: `bench/` of this checkout).
    #[arg(long)]
    bench_dir: Option<PathBuf>,
    /// Print the rows as one JSON list.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct CkksArgs {
    /// Ring degrees as log2 N, comma-separated: 14 (5 levels), 15 (14 levels), 16 (30 levels, dnum 3).
    #[arg(long, value_delimiter = ',', default_value = "14,15,16")]
    log_n: Vec<u32>,
    /// Instead: time every evaluator op (mul_relin_rescale, rotate, rotate_hoisted4 and its sequential
    /// form rotate_hoisted4_seq, conjugate, tensor, rescale, mul_plain, mul_const, add, sub,
    /// drop_level, ntt) at the levels of `--at` of this preset (a CKKS or
    /// a bootstrapping one, e.g. BOOT_N16_L10), the thread counts interleaved per repetition; no OpenFHE.
    #[arg(long)]
    per_level: Option<String>,
    /// Ciphertext levels for `--per-level`.
    #[arg(long, value_delimiter = ',', default_value = "27,20,5")]
    at: Vec<usize>,
    #[command(flatten)]
    common: Common,
}

#[derive(Debug, clap::Args)]
struct KeygenArgs {
    /// The plan written by `fhec compile`.
    plan: PathBuf,
    /// Rayon thread counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Timed key generations per thread count (no warm-up: one generation takes tens of seconds).
    #[arg(long, default_value_t = 1)]
    reps: usize,
    /// Accept the plan's TEST_INSECURE_* parameters.
    #[arg(long)]
    allow_insecure: bool,
}

#[derive(Debug, clap::Args)]
struct BootstrapArgs {
    /// Our bootstrapping preset (BOOT_N16_L10 is the secure one; TEST_INSECURE_* need --allow-insecure).
    #[arg(long, default_value = BOOT_N16)]
    preset: String,
    /// Accept a TEST_INSECURE_* preset (a benchmark protects no data, but the flag keeps the choice explicit).
    #[arg(long)]
    allow_insecure: bool,
    #[command(flatten)]
    common: Common,
}

pub fn run(args: Args) -> Result<(), CliError> {
    match args.what {
        What::Ckks(a) => run_ckks(a),
        What::Bootstrap(a) => run_bootstrap(a),
        What::Keygen(a) => run_keygen(a),
        What::BootstrapServe(a) => run_bootstrap_server(a),
    }
}

/// The secure leveled preset benchmarked at each ring degree (the sizes of the OpenFHE anchors).
fn ckks_preset(log_n: u32) -> Result<&'static str, CliError> {
    match log_n {
        14 => Ok("N14_L5"),
        15 => Ok("N15_L14"),
        16 => Ok("N16_L30"),
        _ => Err(CliError::Usage(format!(
            "fhec bench ckks: --log-n {log_n} has no benchmark preset; use 14, 15 or 16"
        ))),
    }
}

fn run_ckks(args: CkksArgs) -> Result<(), CliError> {
    if let Some(preset) = &args.per_level {
        let rows = level_ops(&LevelBenchConfig {
            preset: preset.clone(),
            levels: args.at.clone(),
            threads: args.common.threads.clone(),
            reps: args.common.reps.unwrap_or(7),
            ops: Vec::new(),
        })
        .map_err(runtime_err)?;
        if args.common.json {
            return print_json(&rows);
        }
        print!("{}", level_table(&rows));
        return Ok(());
    }
    let presets = args
        .log_n
        .iter()
        .map(|&l| ckks_preset(l).map(str::to_string))
        .collect::<Result<Vec<_>, _>>()?;
    let common = &args.common;
    let reps = common.reps.unwrap_or(5);
    // Resolve OpenFHE's side first, so that a missing setup fails before minutes of our timing.
    let openfhe = openfhe_python(common)?;
    eprintln!("timing fhec on {} ...", presets.join(", "));
    let ours = ckks_ours(&BenchConfig {
        presets,
        threads: common.threads.clone(),
        reps,
        ops: Vec::new(),
    })
    .map_err(runtime_err)?;
    let rows = match openfhe {
        Some((python, dir)) => {
            let log_n = args.log_n.iter().map(u32::to_string).collect::<Vec<_>>();
            eprintln!("timing OpenFHE on log N {} ...", log_n.join(","));
            let theirs: Vec<BenchRow> = run_openfhe_script(
                &python,
                &dir.join("openfhe/ckks_bench.py"),
                &["--log-n", &log_n.join(","), "--reps", &reps.to_string()],
            )?;
            merge_openfhe(&ours, &theirs)
        }
        None => ours,
    };
    if common.json {
        print_json(&rows)
    } else {
        println!(
            "{:<18} {:>5} {:>6} {:>7} {:>12} {:>12} {:>8}",
            "op", "log_n", "levels", "threads", "ours_ms", "openfhe_ms", "ratio"
        );
        for r in &rows {
            println!(
                "{:<18} {:>5} {:>6} {:>7} {:>12} {:>12} {:>8}",
                r.op,
                r.log_n,
                r.levels,
                r.threads,
                opt(r.ours_ms, 1),
                opt(r.openfhe_ms, 1),
                opt(r.ratio, 3)
            );
        }
        Ok(())
    }
}

fn run_bootstrap(args: BootstrapArgs) -> Result<(), CliError> {
    let common = &args.common;
    let allow = if args.allow_insecure {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    let openfhe = openfhe_python(common)?;
    // OpenFHE first, in its own process: its ~14 GB are returned when it exits, whereas our allocator
    // may keep the freed key memory mapped, and both at once came within 2 GB of this machine's RAM.
    let theirs: Vec<BootstrapRow> = match openfhe {
        Some((python, dir)) => {
            let log_n = BootstrapPreset::named(&args.preset)
                .map_err(runtime_err)?
                .literal
                .log_n
                .to_string();
            // `--reps 0` (one timed run of ours, no warm-up) still needs one timed OpenFHE call.
            let reps = common.reps.unwrap_or(3).max(1).to_string();
            eprintln!("timing OpenFHE EvalBootstrap at log N {log_n} ...");
            run_openfhe_script(
                &python,
                &dir.join("openfhe/bootstrap_bench.py"),
                &["--log-n", &log_n, "--reps", &reps],
            )?
        }
        None => Vec::new(),
    };
    // The server side runs in a second process of this executable (`bench bootstrap-serve`).
    let server = std::env::current_exe().ok().map(|program| {
        let mut args = vec!["bench".to_string(), "bootstrap-serve".to_string()];
        if matches!(allow, AllowInsecure::YesForTestsOnly) {
            args.push("--allow-insecure".into());
        }
        ServerCommand { program, args }
    });
    let mut rows = bootstrap_ours(
        &args.preset,
        &common.threads,
        common.reps.unwrap_or(3),
        allow,
        !common.json,
        server,
    )
    .map_err(runtime_err)?;
    // Every one of our rows is compared with OpenFHE on one thread, as the issue asks.
    if let Some(single) = theirs.iter().min_by_key(|r| r.threads) {
        for r in &mut rows {
            r.openfhe_ms = single.openfhe_ms;
            r.openfhe_cpu_ms = single.openfhe_cpu_ms;
            r.ratio = match (r.ours_ms, r.openfhe_ms) {
                (Some(a), Some(b)) if b > 0.0 => Some((a / b * 1e4).round() / 1e4),
                _ => None,
            };
        }
    }
    rows.extend(theirs);
    if common.json {
        print_json(&rows)
    } else {
        println!(
            "{:<10} {:>5} {:>6} {:>7} {:>12} {:>12} {:>8} {:>9} {:>9} {:>10}  memory_scope",
            "op",
            "log_n",
            "levels",
            "threads",
            "ours_ms",
            "openfhe_ms",
            "ratio",
            "bits",
            "min_bits",
            "peak_GiB"
        );
        for r in &rows {
            println!(
                "{:<10} {:>5} {:>6} {:>7} {:>12} {:>12} {:>8} {:>9.2} {:>9.2} {:>10.2}  {}",
                r.op,
                r.log_n,
                r.levels,
                r.threads,
                opt(r.ours_ms, 1),
                opt(r.openfhe_ms, 1),
                opt(r.ratio, 3),
                r.precision_bits,
                r.min_precision_bits,
                r.peak_rss_bytes as f64 / f64::from(1u32 << 30),
                r.memory_scope
            );
        }
        Ok(())
    }
}

/// `bench keygen PLAN`: every key `fhec keygen` makes for the plan, generated and dropped (no file
/// writes: the disk's speed is not the generator's), wall and process CPU time per thread count.
fn run_keygen(args: KeygenArgs) -> Result<(), CliError> {
    let bound = crate::encrypted_infer::BoundPlan::load(&args.plan, args.allow_insecure)?;
    let rows = keygen_times(&bound.plan, &bound.params, &args.threads, args.reps)
        .map_err(|e| CliError::Usage(format!("fhec bench keygen: {e}")))?;
    println!("| threads | keys | wall s | CPU s |\n|---|---|---|---|");
    for r in rows {
        println!(
            "| {} | {} | {:.2} | {:.2} |",
            r.threads, r.keys, r.wall_s, r.cpu_s
        );
    }
    Ok(())
}

/// `bench bootstrap-serve`: bootstraps with the keys of the exchange folder and prints the server's
/// report as JSON (the contract of `fhec_runtime::bootstrap::bench::bootstrap_split`).
fn run_bootstrap_server(args: ServeArgs) -> Result<(), CliError> {
    let allow = if args.allow_insecure {
        AllowInsecure::YesForTestsOnly
    } else {
        AllowInsecure::No
    };
    let report = serve(&args.serve, &args.preset, &args.threads, args.reps, allow)
        .map_err(|e| CliError::Usage(format!("fhec bench bootstrap-serve: {e}")))?;
    print_json(&report)
}

/// The Python of the OpenFHE virtual environment and the bench folder, or None with `--no-openfhe`.
fn openfhe_python(common: &Common) -> Result<Option<(PathBuf, PathBuf)>, CliError> {
    if common.no_openfhe {
        return Ok(None);
    }
    let dir = match &common.bench_dir {
        Some(d) => d.clone(),
        None => default_bench_dir(),
    };
    let python = dir.join(".venv-openfhe/bin/python");
    if !python.exists() {
        return Err(CliError::Usage(format!(
            "fhec bench: OpenFHE's side is not set up ({} is missing): run bench/openfhe/setup.sh \
             once, or pass --no-openfhe to time fhec alone",
            python.display()
        )));
    }
    Ok(Some((python, dir)))
}

/// `bench/` of the current directory when it has the scripts, else of the checkout this binary was
/// built from.
fn default_bench_dir() -> PathBuf {
    let here = PathBuf::from("bench");
    if here.join("openfhe").is_dir() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bench")
}

/// Runs one of the OpenFHE scripts with `--json` and parses its rows (bench/README.md's contract:
/// stdout is one JSON list, a failure exits non-zero).
fn run_openfhe_script<T: serde::de::DeserializeOwned>(
    python: &Path,
    script: &Path,
    args: &[&str],
) -> Result<T, CliError> {
    let out = Command::new(python)
        .arg(script)
        .args(args)
        .args(["--threads", "1", "--json"])
        .output()
        .map_err(|e| {
            CliError::Usage(format!(
                "fhec bench: cannot start {} {}: {e}",
                python.display(),
                script.display()
            ))
        })?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr.lines().last().unwrap_or("(no message)");
        return Err(CliError::Usage(format!(
            "fhec bench: {} failed ({}): {last}",
            script.display(),
            out.status
        )));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| {
        CliError::Usage(format!(
            "fhec bench: {} printed rows that do not parse as the JSON contract of bench/README.md: {e}",
            script.display()
        ))
    })
}

fn runtime_err(e: fhec_runtime::RuntimeError) -> CliError {
    CliError::Usage(format!("fhec bench: {e}"))
}

fn print_json<T: serde::Serialize>(rows: &T) -> Result<(), CliError> {
    let text = serde_json::to_string(rows)
        .map_err(|e| CliError::Usage(format!("fhec bench: cannot print the rows: {e}")))?;
    println!("{text}");
    Ok(())
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}
