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
//! `--encode [--preset BOOT_N16_L14] [--at 2,8,14,28] [--periods 16,1024,16384,32768] [--reps 9]
//!       [--threads 1]` times `Encoder::encode_periodic` (the executor's constant encoding) per level and
//! period, process CPU and wall ms (medians), without keys (cheap at N = 2^16).
//! `--key-load [--preset BOOT_N16_L14] [--at 2,8,14,28] [--reps 7] [--threads 2]` writes one rotation
//! key (made for the top level) to an evaluation-key file in the temp dir and times
//! `EvalKeyFile::load_up_to` cut to each level (the executor's key-window load), wall and process CPU ms.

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
        // `vector` is the dispatch the key switches run; `split` the same with the 60-bit targets on
        // the 30-bit split product (before session 10's IFMA wide product), alternated in one process.
        for (name, scalar, simd, split) in
            fhec_runtime::bench::conversion_comparison_ab(&preset, 9)?
        {
            println!(
                "{name:<26} scalar {scalar:>8.2} ms  vector {simd:>8.2} ms  ({:.2}x, thread CPU time)  split {split:>8.2} ms (vector/split {:.3})",
                scalar / simd,
                simd / split
            );
        }
        return Ok(());
    }
    if std::env::args().nth(1).as_deref() == Some("--levels") {
        return levels(args.skip(1));
    }
    if std::env::args().nth(1).as_deref() == Some("--key-load") {
        return key_loads(args.skip(1));
    }
    if std::env::args().nth(1).as_deref() == Some("--encode") {
        return encodes(args.skip(1));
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

/// `--encode`: `Encoder::encode_periodic` per level and period (one warm-up, then the median of the
/// reps; each plaintext is dropped before the next, as the executor's cache drops them).
fn encodes(mut args: impl Iterator<Item = String>) -> Result<(), Box<dyn std::error::Error>> {
    use fhec_ir::ckks_params::AllowInsecure;
    use fhec_runtime::ckks::{Encoder, Parameters};
    use num_complex::Complex64;
    let mut preset = "BOOT_N16_L14".to_string();
    let mut levels = vec![2, 8, 14, 28];
    let mut periods = vec![16, 1024, 16384, 32768];
    let mut reps = 9usize;
    let mut threads = 1usize;
    let numbers = |v: &str| -> Result<Vec<usize>, std::num::ParseIntError> {
        list(v).iter().map(|s| s.parse()).collect()
    };
    while let Some(flag) = args.next() {
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--preset" => preset = value,
            "--at" => levels = numbers(&value)?,
            "--periods" => periods = numbers(&value)?,
            "--reps" => reps = value.parse()?,
            "--threads" => threads = value.parse()?,
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let params = match fhec_runtime::bootstrap::BootstrapPreset::named(&preset) {
        Ok(boot) => Parameters::new(&boot.literal, AllowInsecure::No)?,
        Err(_) => Parameters::preset(&preset, AllowInsecure::No)?,
    };
    let encoder = Encoder::new(&params);
    let slots = params.max_slots();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    println!(
        "{preset}: encode_periodic on {slots} slots, {threads} thread(s), median of {reps} (ms)"
    );
    println!(
        "{:>6} {:>8} {:>10} {:>10}",
        "level", "period", "cpu", "wall"
    );
    for &level in levels.iter().filter(|&&l| l <= params.max_level()) {
        let scale = params.q()[level] as f64;
        for &p in periods.iter().filter(|&&p| p >= 1 && p <= slots) {
            let period: Vec<Complex64> = (0..p)
                .map(|i| Complex64::new((i as f64 * 0.71).sin(), 0.0))
                .collect();
            let (mut cpu, mut wall) = (Vec::new(), Vec::new());
            pool.install(|| -> Result<(), fhec_runtime::error::RuntimeError> {
                drop(encoder.encode_periodic(&period, slots, level, scale, false)?);
                for _ in 0..reps.max(1) {
                    let t = cpu_time::ProcessTime::now();
                    let w = std::time::Instant::now();
                    drop(encoder.encode_periodic(&period, slots, level, scale, false)?);
                    cpu.push(t.elapsed().as_secs_f64() * 1e3);
                    wall.push(w.elapsed().as_secs_f64() * 1e3);
                }
                Ok(())
            })?;
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            println!(
                "{level:>6} {p:>8} {:>10.3} {:>10.3}",
                median(&mut cpu),
                median(&mut wall)
            );
        }
    }
    Ok(())
}

/// `--key-load`: one rotation key read back from a key file, cut to each level.
fn key_loads(mut args: impl Iterator<Item = String>) -> Result<(), Box<dyn std::error::Error>> {
    use fhec_ir::ckks_params::AllowInsecure;
    use fhec_ir::plan::{Plan, PLAN_FORMAT_VERSION};
    use fhec_runtime::ckks::{KeyGenerator, Parameters};
    use fhec_runtime::exec::files::{eval_keys_to_bytes, EvalKeyFile};
    let mut preset = "BOOT_N16_L14".to_string();
    let mut levels = vec![2, 8, 14, 28];
    let mut reps = 7usize;
    let mut threads = 2usize;
    let numbers = |v: &str| -> Result<Vec<usize>, std::num::ParseIntError> {
        list(v).iter().map(|s| s.parse()).collect()
    };
    while let Some(flag) = args.next() {
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--preset" => preset = value,
            "--at" => levels = numbers(&value)?,
            "--reps" => reps = value.parse()?,
            "--threads" => threads = value.parse()?,
            _ => return Err(format!("unknown flag {flag}").into()),
        }
    }
    let params = match fhec_runtime::bootstrap::BootstrapPreset::named(&preset) {
        Ok(boot) => Parameters::new(&boot.literal, AllowInsecure::No)?,
        Err(_) => Parameters::preset(&preset, AllowInsecure::No)?,
    };
    // A plan matters to the key file only for its fingerprint and whether it bootstraps.
    let plan = Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "key-load bench".into(),
        model_fingerprint: "key-load bench".into(),
        source_model: None,
        params: params.literal().clone(),
        bootstrap: None,
        slots: params.slots(),
        inputs: Vec::new(),
        outputs: Vec::new(),
        constants: Vec::new(),
        instrs: Vec::new(),
        rotations: Vec::new(),
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: Vec::new(),
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let path = std::env::temp_dir().join(format!("fhec-key-load-{}.keys", std::process::id()));
    let g = pool
        .install(
            || -> Result<u64, Box<dyn std::error::Error + Send + Sync>> {
                let mut kg = KeyGenerator::new(&params)?;
                let keys = kg.evaluation_keys(&[1], false);
                let g = keys.galois_elements().next().ok_or("no Galois key made")?;
                std::fs::write(&path, eval_keys_to_bytes(&plan, &keys))?;
                Ok(g)
            },
        )
        .map_err(|e| e as Box<dyn std::error::Error>)?;
    let file = EvalKeyFile::open(&path, &plan, &params)?;
    println!(
        "{preset}: one rotation key ({:.1} MB on disk), load_up_to, {threads} thread(s), median of {reps} (ms)",
        file.stored_bytes(g) as f64 / 1e6
    );
    println!("{:>6} {:>10} {:>10}", "level", "cpu", "wall");
    let result = pool.install(|| -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        for &level in levels.iter().filter(|&&l| l <= params.max_level()) {
            drop(file.load_up_to(g, Some(level))?);
            let (mut cpu, mut wall) = (Vec::new(), Vec::new());
            for _ in 0..reps.max(1) {
                let t = cpu_time::ProcessTime::now();
                let w = std::time::Instant::now();
                drop(file.load_up_to(g, Some(level))?);
                cpu.push(t.elapsed().as_secs_f64() * 1e3);
                wall.push(w.elapsed().as_secs_f64() * 1e3);
            }
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            println!(
                "{level:>6} {:>10.3} {:>10.3}",
                median(&mut cpu),
                median(&mut wall)
            );
        }
        Ok(())
    });
    std::fs::remove_file(&path)?;
    result.map_err(|e| e as Box<dyn std::error::Error>)
}
