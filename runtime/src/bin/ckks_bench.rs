//! Prints our CKKS benchmark rows as JSON (the rows of `fhec bench ckks --json` without OpenFHE).
//!
//! Run: `cargo run --release -p fhec-runtime --bin ckks_bench -- [--presets N14_L5,N15_L14,N16_L30]
//!       [--threads 1,2] [--reps 5] [--ops rotate,mul_relin_rescale] [--openfhe FILE.json]`
//! With `--openfhe`, the rows of bench/openfhe/ckks_bench.py --json in FILE are merged in with ratios.
//! `--profile [PRESET [THREADS]]` prints the per-phase times of one rotation's key switch (wall time with
//! more than one thread); `--conversions [PRESET]`
//! the paired scalar/IFMA basis-conversion times.
//! `--levels [--preset BOOT_N16_L10] [--at 27,20,5] [--threads 1,2] [--reps 7] [--ops add,rotate] [--json]`
//! times every evaluator op at those ciphertext levels, the thread counts interleaved per repetition
//! (paired speed-ups), and prints a table (or the rows as JSON).

use fhec_runtime::bench::{
    ckks_ours, level_ops, level_table, merge_openfhe, BenchConfig, BenchRow, LevelBenchConfig,
};

fn list(value: &str) -> Vec<String> {
    value
        .split(',')
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = BenchConfig::default();
    let mut openfhe: Option<String> = None;
    let mut args = std::env::args().skip(1);
    if std::env::args().nth(1).as_deref() == Some("--profile") {
        let preset = std::env::args().nth(2).unwrap_or_else(|| "N16_L30".into());
        let threads: usize = std::env::args().nth(3).map_or(Ok(1), |t| t.parse())?;
        let clock = if threads > 1 { "wall" } else { "thread CPU" };
        for (phase, ms) in fhec_runtime::bench::key_switch_profile_threads(&preset, 5, threads)? {
            println!("{phase:<20} {ms:>9.2} ms ({clock} time, {threads} threads)");
        }
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("--conversions") {
        let preset = std::env::args().nth(2).unwrap_or_else(|| "N16_L30".into());
        for (name, scalar, simd) in fhec_runtime::bench::conversion_comparison(&preset, 9)? {
            println!(
                "{name:<26} scalar {scalar:>8.2} ms  vector {simd:>8.2} ms  ({:.2}x, thread CPU time)",
                scalar / simd
            );
        }
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("--levels") {
        return levels(args.skip(1));
    }
    while let Some(flag) = args.next() {
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--presets" => config.presets = list(&value),
            "--threads" => {
                config.threads = list(&value)
                    .iter()
                    .map(|s| s.parse())
                    .collect::<Result<_, _>>()?
            }
            "--reps" => config.reps = value.parse()?,
            "--ops" => config.ops = list(&value),
            "--openfhe" => openfhe = Some(value),
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let mut rows = ckks_ours(&config)?;
    if let Some(path) = openfhe {
        let theirs: Vec<BenchRow> = serde_json::from_str(&std::fs::read_to_string(path)?)?;
        rows = merge_openfhe(&rows, &theirs);
    }
    println!("{}", serde_json::to_string(&rows)?);
    Ok(())
}

/// `--levels`: the per-level op benchmark.
fn levels(mut args: impl Iterator<Item = String>) -> Result<(), Box<dyn std::error::Error>> {
    let mut config = LevelBenchConfig::default();
    let mut json = false;
    let numbers = |v: &str| -> Result<Vec<usize>, std::num::ParseIntError> {
        list(v).iter().map(|s| s.parse()).collect()
    };
    while let Some(flag) = args.next() {
        if flag == "--json" {
            json = true;
            continue;
        }
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--preset" => config.preset = value,
            "--at" => config.levels = numbers(&value)?,
            "--threads" => config.threads = numbers(&value)?,
            "--reps" => config.reps = value.parse()?,
            "--ops" => config.ops = list(&value),
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let rows = level_ops(&config)?;
    if json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        print!("{}", level_table(&rows));
    }
    Ok(())
}
