//! Benchmarks of the CKKS engine on the operations and sizes of the OpenFHE comparison (issue 4): encode,
//! encrypt, mul_relin_rescale, rotate and rotate_hoisted16, each the median wall time of `reps` runs after
//! a warm-up, inside a rayon pool of the given thread count. `merge_openfhe` joins OpenFHE's rows (from
//! bench/openfhe/ckks_bench.py --json) into ours and fills in the ratios.

use std::time::Instant;

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

use crate::ckks::{Encoder, Encryptor, Evaluator, KeyGenerator, Parameters};
use crate::error::RuntimeError;
use fhec_ir::ckks_params::AllowInsecure;

/// The operations, in report order.
pub const OPS: [&str; 5] = [
    "encode",
    "encrypt",
    "mul_relin_rescale",
    "rotate",
    "rotate_hoisted16",
];

/// One row of the comparison: times in milliseconds, `ratio` = ours / OpenFHE.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BenchRow {
    pub op: String,
    pub log_n: u32,
    pub levels: usize,
    pub threads: usize,
    #[serde(default)]
    pub ours_ms: Option<f64>,
    #[serde(default)]
    pub openfhe_ms: Option<f64>,
    #[serde(default)]
    pub ratio: Option<f64>,
    /// Our process CPU time per run (all threads), ms: on a loaded shared machine the single-thread CPU
    /// time stays close to the unloaded wall time, so it is reported beside the wall figure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ours_cpu_ms: Option<f64>,
}

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Parameter presets (see `CkksParamsLiteral::preset`), e.g. "N14_L5", "N15_L14", "N16_L30".
    pub presets: Vec<String>,
    /// Rayon thread counts, e.g. [1, 2].
    pub threads: Vec<usize>,
    /// Timed runs per figure (after one warm-up).
    pub reps: usize,
    /// Restrict to these ops (all of `OPS` when empty).
    pub ops: Vec<String>,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            presets: vec!["N14_L5".into(), "N15_L14".into(), "N16_L30".into()],
            threads: vec![1, 2],
            reps: 5,
            ops: Vec::new(),
        }
    }
}

/// Median (wall, process CPU) milliseconds of `run` over `reps` runs after one warm-up.
fn median_ms(
    reps: usize,
    mut run: impl FnMut() -> Result<(), RuntimeError>,
) -> Result<(f64, f64), RuntimeError> {
    run()?;
    let mut wall = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let start = Instant::now();
        let start_cpu = cpu_time::ProcessTime::try_now().ok();
        run()?;
        wall.push(start.elapsed().as_secs_f64() * 1e3);
        if let Some(t) = start_cpu.and_then(|t| t.try_elapsed().ok()) {
            cpu.push(t.as_secs_f64() * 1e3);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    Ok((median(&mut wall), median(&mut cpu)))
}

/// Times our engine. Rows come in the order preset, threads, op.
pub fn ckks_ours(config: &BenchConfig) -> Result<Vec<BenchRow>, RuntimeError> {
    let wanted = |op: &str| config.ops.is_empty() || config.ops.iter().any(|o| o == op);
    let mut rows = Vec::new();
    for preset in &config.presets {
        let params = Parameters::preset(preset, AllowInsecure::No)?;
        let hoisted: Vec<i64> = (1..=16).collect();
        let rotations: Vec<i64> = if wanted("rotate_hoisted16") {
            hoisted.clone()
        } else {
            vec![1]
        };
        let mut kg = KeyGenerator::new(&params)?;
        let pk = kg.public_key();
        let keys = kg.evaluation_keys(&rotations, false);
        let encoder = Encoder::new(&params);
        let mut encryptor = Encryptor::new(&params, pk)?;
        let eval = Evaluator::new(&params, keys)?;
        let slots = params.slots();
        let values: Vec<Complex64> = (0..slots)
            .map(|i| Complex64::new(((i * 7919) % 2001) as f64 / 1000.0 - 1.0, 0.0))
            .collect();
        let level = params.max_level();
        let scale = params.default_scale();
        let pt = encoder.encode_complex(&values, slots, level, scale)?;
        let ct = encryptor.encrypt(&pt)?;
        for &threads in &config.threads {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .map_err(|_| RuntimeError::Internal {
                    what: "could not build the rayon pool",
                })?;
            for op in OPS.iter().filter(|op| wanted(op)) {
                let (ms, cpu_ms) = pool.install(|| -> Result<(f64, f64), RuntimeError> {
                    match *op {
                        "encode" => median_ms(config.reps, || {
                            encoder
                                .encode_complex(&values, slots, level, scale)
                                .map(drop)
                        }),
                        "encrypt" => median_ms(config.reps, || encryptor.encrypt(&pt).map(drop)),
                        "mul_relin_rescale" => {
                            median_ms(config.reps, || eval.mul_relin_rescale(&ct, &ct).map(drop))
                        }
                        "rotate" => median_ms(config.reps, || eval.rotate(&ct, 1).map(drop)),
                        _ => {
                            median_ms(config.reps, || eval.rotate_hoisted(&ct, &hoisted).map(drop))
                        }
                    }
                })?;
                rows.push(BenchRow {
                    op: op.to_string(),
                    log_n: params.log_n(),
                    levels: level,
                    threads,
                    ours_ms: Some((ms * 1000.0).round() / 1000.0),
                    openfhe_ms: None,
                    ratio: None,
                    ours_cpu_ms: cpu_ms
                        .is_finite()
                        .then_some((cpu_ms * 1000.0).round() / 1000.0),
                });
            }
        }
    }
    Ok(rows)
}

/// The operations of the per-level benchmark (`level_ops`): the evaluator ops a bootstrap runs, each
/// through its allocating form (what callers pay, copies included). `ntt` is an INTT and an NTT of one
/// polynomial at the level, `drop_level` drops one prime. `rotate_hoisted4` is four hoisted rotations
/// with their key switches side by side, `rotate_hoisted4_seq` the same one after the other.
/// `rotate_mul_sum8` is sum_t rot_t(x) * pt_t over the rotations 1..8 by `Evaluator::rotate_mul_plain_sum`
/// (double hoisting: one ModDown pair for the sum), `rotate_mul_sum8_single` the same sum from the eight
/// hoisted rotations (one ModDown pair each), eight plaintext products and seven additions.
pub const LEVEL_OPS: [&str; 15] = [
    "mul_relin_rescale",
    "rotate",
    "rotate_hoisted4",
    "rotate_hoisted4_seq",
    "rotate_mul_sum8",
    "rotate_mul_sum8_single",
    "conjugate",
    "tensor",
    "rescale",
    "mul_plain",
    "mul_const",
    "add",
    "sub",
    "drop_level",
    "ntt",
];

/// One row of the per-level benchmark: one op at one ciphertext level on one thread count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelRow {
    pub op: String,
    pub preset: String,
    pub log_n: u32,
    /// The ciphertext level (q_0..q_level).
    pub level: usize,
    /// Bits of q_level, the prime a rescale at this level divides by.
    pub top_prime_bits: u32,
    /// How many of q_0..q_level are above 2^51 (outside the IFMA kernels' range).
    pub wide_primes: usize,
    pub threads: usize,
    /// Median wall time, ms.
    pub ours_ms: f64,
    /// Median process CPU time (all threads), ms.
    pub ours_cpu_ms: f64,
    /// Median 1-thread wall time / median wall time of this row, both from the same interleaved
    /// repetitions (absent when 1 thread was not measured).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speedup: Option<f64>,
}

/// What `level_ops` measures.
#[derive(Clone, Debug)]
pub struct LevelBenchConfig {
    /// A bootstrapping preset (`BOOT_N16_L10`) or a CKKS preset (`N16_L30`).
    pub preset: String,
    /// Ciphertext levels; those above the preset's top level are skipped.
    pub levels: Vec<usize>,
    pub threads: Vec<usize>,
    pub reps: usize,
    /// Restrict to these ops (all of `LEVEL_OPS` when empty).
    pub ops: Vec<String>,
}

impl Default for LevelBenchConfig {
    fn default() -> Self {
        Self {
            preset: crate::bootstrap::params::BOOT_N16.into(),
            levels: vec![27, 20, 5],
            threads: vec![1, 2],
            reps: 7,
            ops: Vec::new(),
        }
    }
}

/// The parameters of a bootstrapping preset's chain, or of a CKKS preset (never insecure ones).
fn bench_parameters(preset: &str) -> Result<Parameters, RuntimeError> {
    match crate::bootstrap::BootstrapPreset::named(preset) {
        Ok(boot) => Parameters::new(&boot.literal, AllowInsecure::No),
        Err(_) => Parameters::preset(preset, AllowInsecure::No),
    }
}

/// Times the evaluator's ops at several levels of one preset, on every thread count of the config. The
/// thread counts alternate inside each repetition (after one warm-up each), so that the speed-ups are
/// paired same-run ratios of medians. Rows come in the order level, op, threads.
pub fn level_ops(config: &LevelBenchConfig) -> Result<Vec<LevelRow>, RuntimeError> {
    let wanted = |op: &str| config.ops.is_empty() || config.ops.iter().any(|o| o == op);
    let params = bench_parameters(&config.preset)?;
    let mut kg = KeyGenerator::new(&params)?;
    let pk = kg.public_key();
    let hoisted: Vec<i64> = vec![1, 2, 3, 4];
    let summed: Vec<i64> = (1..=8).collect();
    let keys = kg.evaluation_keys(
        if wanted("rotate_mul_sum8") || wanted("rotate_mul_sum8_single") {
            &summed
        } else if wanted("rotate_hoisted4") || wanted("rotate_hoisted4_seq") {
            &hoisted
        } else {
            &hoisted[..1]
        },
        wanted("conjugate"),
    );
    let encoder = Encoder::new(&params);
    let mut encryptor = Encryptor::new(&params, pk)?;
    let eval = Evaluator::new(&params, keys)?;
    let ring = params.ring();
    let slots = params.slots();
    let values: Vec<Complex64> = (0..slots)
        .map(|i| Complex64::new(((i * 7919) % 2001) as f64 / 1000.0 - 1.0, 0.0))
        .collect();
    let pools = config
        .threads
        .iter()
        .map(|&t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .map_err(|_| RuntimeError::Internal {
                    what: "could not build the rayon pool",
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let round3 = |x: f64| (x * 1000.0).round() / 1000.0;
    let mut rows = Vec::new();
    for &level in config.levels.iter().filter(|&&l| l <= params.max_level()) {
        let scale = params.default_scale();
        let pt = encoder.encode_complex(&values, slots, level, scale)?;
        let ct = encryptor.encrypt(&pt)?;
        let plain = encoder.encode_complex(&values, slots, level, params.q()[level] as f64)?;
        let sum_plains = if wanted("rotate_mul_sum8") {
            (0..summed.len())
                .map(|_| encoder.encode_extended(&values, slots, level, params.q()[level] as f64))
                .collect::<Result<Vec<_>, _>>()?
        } else {
            Vec::new()
        };
        let sum_terms: Vec<(i64, &crate::ckks::Plaintext)> =
            summed.iter().copied().zip(&sum_plains).collect();
        let mut poly = ct.polys[0].clone();
        let top_prime_bits = 64 - params.q()[level].leading_zeros();
        let wide_primes = params.q()[..=level]
            .iter()
            .filter(|&&q| q >= 1 << 51)
            .count();
        for op in LEVEL_OPS.iter().filter(|op| wanted(op)) {
            if level == 0 && matches!(*op, "mul_relin_rescale" | "rescale" | "drop_level") {
                continue;
            }
            let mut run = || -> Result<(), RuntimeError> {
                match *op {
                    "mul_relin_rescale" => eval.mul_relin_rescale(&ct, &ct).map(drop),
                    "rotate" => eval.rotate(&ct, 1).map(drop),
                    "rotate_hoisted4" => eval.rotate_hoisted(&ct, &hoisted).map(drop),
                    "rotate_hoisted4_seq" => {
                        eval.rotate_hoisted_sequential(&ct, &hoisted).map(drop)
                    }
                    "rotate_mul_sum8" => eval.rotate_mul_plain_sum(&ct, &sum_terms).map(drop),
                    "rotate_mul_sum8_single" => {
                        let rotated = eval.rotate_hoisted_sequential(&ct, &summed)?;
                        let mut sum = eval.mul_plain(&rotated[0], &plain)?;
                        for r in &rotated[1..] {
                            eval.add_assign(&mut sum, &eval.mul_plain(r, &plain)?)?;
                        }
                        Ok(())
                    }
                    "conjugate" => eval.conjugate(&ct).map(drop),
                    "tensor" => eval.mul_no_relin(&ct, &ct).map(drop),
                    "rescale" => eval.rescale(&ct).map(drop),
                    "mul_plain" => eval.mul_plain(&ct, &plain).map(drop),
                    "mul_const" => eval.mul_const_real(&ct, 0.75).map(drop),
                    "add" => eval.add(&ct, &ct).map(drop),
                    "sub" => eval.sub(&ct, &ct).map(drop),
                    "drop_level" => eval.drop_level(&ct, level - 1).map(drop),
                    _ => {
                        ring.to_coeff(&mut poly);
                        ring.to_ntt(&mut poly);
                        Ok(())
                    }
                }
            };
            let mut wall = vec![Vec::new(); pools.len()];
            let mut cpu = vec![Vec::new(); pools.len()];
            for rep in 0..config.reps.max(1) + 1 {
                for (t, pool) in pools.iter().enumerate() {
                    let (w, c) = pool.install(|| -> Result<(f64, f64), RuntimeError> {
                        let start = Instant::now();
                        let start_cpu = cpu_time::ProcessTime::try_now().ok();
                        run()?;
                        let c = start_cpu
                            .and_then(|t| t.try_elapsed().ok())
                            .map_or(f64::NAN, |d| d.as_secs_f64() * 1e3);
                        Ok((start.elapsed().as_secs_f64() * 1e3, c))
                    })?;
                    // Repetition 0 warms up (pools, buffers, caches).
                    if rep > 0 {
                        wall[t].push(w);
                        cpu[t].push(c);
                    }
                }
            }
            let medians: Vec<(f64, f64)> = wall
                .iter_mut()
                .zip(cpu.iter_mut())
                .map(|(w, c)| (median(w), median(c)))
                .collect();
            let single = config
                .threads
                .iter()
                .position(|&t| t == 1)
                .map(|i| medians[i].0);
            for (&threads, &(w, c)) in config.threads.iter().zip(&medians) {
                rows.push(LevelRow {
                    op: op.to_string(),
                    preset: config.preset.clone(),
                    log_n: params.log_n(),
                    level,
                    top_prime_bits,
                    wide_primes,
                    threads,
                    ours_ms: round3(w),
                    ours_cpu_ms: round3(c),
                    speedup: single.map(|s| (s / w * 1000.0).round() / 1000.0),
                });
            }
        }
    }
    Ok(rows)
}

/// Prints `level_ops` rows as a table, one line per (level, op) with every thread count side by side.
pub fn level_table(rows: &[LevelRow]) -> String {
    let mut out = String::from(
        "| level | top prime | >2^51 primes | op | threads: wall ms (CPU ms) | speed-up |\n|---|---|---|---|---|---|\n",
    );
    let mut i = 0;
    while i < rows.len() {
        let first = &rows[i];
        let group: Vec<&LevelRow> = rows[i..]
            .iter()
            .take_while(|r| r.level == first.level && r.op == first.op)
            .collect();
        let times: Vec<String> = group
            .iter()
            .map(|r| format!("{}: {:.2} ({:.2})", r.threads, r.ours_ms, r.ours_cpu_ms))
            .collect();
        let speedups: Vec<String> = group
            .iter()
            .filter(|r| r.threads != 1)
            .filter_map(|r| r.speedup.map(|s| format!("{s:.2}x")))
            .collect();
        out.push_str(&format!(
            "| {} | {} bits | {} | {} | {} | {} |\n",
            first.level,
            first.top_prime_bits,
            first.wide_primes,
            first.op,
            times.join(", "),
            speedups.join(", ")
        ));
        i += group.len();
    }
    out
}

/// Fills `openfhe_ms` and `ratio` of our rows from OpenFHE's single-thread rows (same op and log_n):
/// every one of our rows, whatever its thread count, is compared with OpenFHE on one thread, as the issue
/// asks. OpenFHE rows without a match are appended as they are.
pub fn merge_openfhe(ours: &[BenchRow], openfhe: &[BenchRow]) -> Vec<BenchRow> {
    let single = |op: &str, log_n: u32| {
        openfhe
            .iter()
            .filter(|r| r.op == op && r.log_n == log_n)
            .min_by_key(|r| r.threads)
            .and_then(|r| r.openfhe_ms)
    };
    let mut out: Vec<BenchRow> = ours
        .iter()
        .map(|r| {
            let theirs = single(&r.op, r.log_n);
            let ratio = match (r.ours_ms, theirs) {
                (Some(a), Some(b)) if b > 0.0 => Some((a / b * 1e4).round() / 1e4),
                _ => None,
            };
            BenchRow {
                openfhe_ms: theirs,
                ratio,
                ..r.clone()
            }
        })
        .collect();
    for r in openfhe {
        if !ours.iter().any(|o| o.op == r.op && o.log_n == r.log_n) {
            out.push(r.clone());
        }
    }
    out
}

/// Per-phase CPU time (ms, median of `reps`) of one rotation's key switch on one thread: where the time
/// goes, for optimisation. Phases: INTT of c1, ModUp conversions, NTT of the extended digits, key inner
/// product, ModDown (both halves), rescale of one ciphertext; then the scalar key inner product (paired
/// with the IFMA one), and mul_relin_rescale's tensor product and fused ModDown+rescale (both halves).
pub fn key_switch_profile(preset: &str, reps: usize) -> Result<Vec<(String, f64)>, RuntimeError> {
    key_switch_profile_threads(preset, reps, 1)
}

/// `key_switch_profile` in a rayon pool of `threads` threads: with more than one thread the phases are
/// timed by the wall clock (the calling thread's CPU time would miss the other threads' work), so run it
/// on an idle machine. The last rows are whole operations: `rotate` and `mul_relin_rescale`.
pub fn key_switch_profile_threads(
    preset: &str,
    reps: usize,
    threads: usize,
) -> Result<Vec<(String, f64)>, RuntimeError> {
    use crate::ckks::keyswitch::{key_inner_product, mod_down};
    use crate::ring::automorphism::{galois_element_for_rotation, ntt_permutation};
    use crate::ring::{Form, RnsPoly};
    use cpu_time::ThreadTime;
    enum Stamp {
        Cpu(Option<ThreadTime>),
        Wall(Instant),
    }
    let stamp = || {
        if threads > 1 {
            Stamp::Wall(Instant::now())
        } else {
            Stamp::Cpu(ThreadTime::try_now().ok())
        }
    };
    let ms = |t: Stamp| match t {
        Stamp::Cpu(t) => t
            .and_then(|t| t.try_elapsed().ok())
            .map_or(f64::NAN, |d| d.as_secs_f64() * 1e3),
        Stamp::Wall(t) => t.elapsed().as_secs_f64() * 1e3,
    };
    let params = Parameters::preset(preset, AllowInsecure::No)?;
    let mut kg = KeyGenerator::new(&params)?;
    let g = galois_element_for_rotation(1, params.n());
    let key = kg.galois_key(g);
    let perm = ntt_permutation(params.eval_exponents(), g);
    let pk = kg.public_key();
    let encoder = Encoder::new(&params);
    let mut encryptor = Encryptor::new(&params, pk)?;
    let pt = encoder.encode_real(
        &[0.5; 8],
        params.slots(),
        params.max_level(),
        params.default_scale(),
    )?;
    let ct = encryptor.encrypt(&pt)?;
    let eval = Evaluator::new(&params, kg.evaluation_keys(&[1], false))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|_| RuntimeError::Internal {
            what: "could not build the rayon pool",
        })?;
    pool.install(|| {
        let ring = params.ring();
        let n = params.n();
        let c1 = &ct.polys[1];
        let level = c1.q_len() - 1;
        let q_len = level + 1;
        let mut phases: Vec<(String, Vec<f64>)> = [
            "intt",
            "modup_convert",
            "modup_ntt",
            "inner_product",
            "moddown",
            "rescale",
            "inner_product_scalar",
            "tensor",
            "moddown_rescale",
            "rotate",
            "mul_relin_rescale",
        ]
        .iter()
        .map(|s| (s.to_string(), Vec::new()))
        .collect();
        for _ in 0..reps.max(1) {
            let t = stamp();
            let mut coeff = c1.clone();
            // As the key switch does it: without the 1/N pass, which ModUp's constants absorb.
            ring.for_each_limb(&mut coeff, |_, plan, limb| plan.inverse_unnormalized(limb));
            coeff.set_form(Form::Coeff);
            phases[0].1.push(ms(t));
            let alpha = params.alpha();
            let mut digits = Vec::new();
            let (mut t_conv, mut t_ntt) = (0.0, 0.0);
            for d in 0..params.digits_at(level) {
                let lo = d * alpha;
                let hi = ((d + 1) * alpha).min(q_len);
                let mut ext = RnsPoly::zero(n, q_len, params.p().len(), Form::Ntt);
                let t = stamp();
                let outs: Vec<&mut [u64]> = ext
                    .data_mut()
                    .chunks_mut(n)
                    .enumerate()
                    .filter(|(i, _)| *i < lo || *i >= hi)
                    .map(|(_, s)| s)
                    .collect();
                params
                    .modup(level, d)
                    .convert(n, &coeff.data()[lo * n..hi * n], outs);
                t_conv += ms(t);
                let t = stamp();
                for (i, limb) in ext.data_mut().chunks_mut(n).enumerate() {
                    if i < lo || i >= hi {
                        ring.plan(q_len, i).forward(limb);
                    }
                }
                t_ntt += ms(t);
                digits.push(ext);
            }
            phases[1].1.push(t_conv);
            phases[2].1.push(t_ntt);
            let dec = crate::ckks::keyswitch::Decomposition { level, digits };
            let t = stamp();
            let (a0, a1) = key_inner_product(&params, &dec, &key, Some(&perm));
            phases[3].1.push(ms(t));
            let t = stamp();
            let _ = (mod_down(&params, a0), mod_down(&params, a1));
            phases[4].1.push(ms(t));
            let mut c = c1.clone();
            let t = stamp();
            crate::ckks::evaluator::rescale_poly(&params, &mut c);
            phases[5].1.push(ms(t));
            // The scalar inner product in the same repetition, for a paired comparison.
            let t = stamp();
            let _ = crate::ckks::keyswitch::key_inner_product_with(
                &params,
                &dec,
                &key,
                Some(&perm),
                false,
            );
            phases[6].1.push(ms(t));
            // mul_relin_rescale's own phases: the tensor product, and ModDown fused with the rescale.
            let t = stamp();
            let _ = eval.mul_no_relin(&ct, &ct)?;
            phases[7].1.push(ms(t));
            let (a0, a1) = key_inner_product(&params, &dec, &key, None);
            let t = stamp();
            let _ = (
                crate::ckks::keyswitch::mod_down_rescale(&params, a0),
                crate::ckks::keyswitch::mod_down_rescale(&params, a1),
            );
            phases[8].1.push(ms(t));
            let t = stamp();
            drop(eval.rotate(&ct, 1)?);
            phases[9].1.push(ms(t));
            let t = stamp();
            drop(eval.mul_relin_rescale(&ct, &ct)?);
            phases[10].1.push(ms(t));
        }
        Ok(phases
            .into_iter()
            .map(|(name, mut v)| {
                v.sort_by(f64::total_cmp);
                (name, v[v.len() / 2])
            })
            .collect())
    })
}

/// Paired single-thread comparison of the scalar and the vector (AVX-512 IFMA, or 64-bit AVX-512 where a
/// prime is at or above 2^51) basis conversions at the top level of `preset` (a CKKS or a bootstrapping
/// preset): the ModUp of digit 0 and the (centred) ModDown, thread CPU ms, median of `reps`, the two
/// paths alternating within each repetition. Rows: (conversion, scalar_ms, simd_ms or NaN without IFMA).
pub fn conversion_comparison(
    preset: &str,
    reps: usize,
) -> Result<Vec<(String, f64, f64)>, RuntimeError> {
    Ok(conversion_comparison_ab(preset, reps)?
        .into_iter()
        .map(|(name, scalar, simd, _)| (name, scalar, simd))
        .collect())
}

/// `conversion_comparison` with a third path in the same alternation, the vector path with the 60-bit
/// targets on the 30-bit split product (`BasisConverter::without_wide_ifma`, the kernels before session
/// 10), and a third row, the ModUp of the top level's last digit (60-bit sources on the bootstrap
/// presets). Rows: (conversion, scalar_ms, simd_ms, split_ms), NaN where a path does not run.
pub fn conversion_comparison_ab(
    preset: &str,
    reps: usize,
) -> Result<Vec<(String, f64, f64, f64)>, RuntimeError> {
    use cpu_time::ThreadTime;
    let params = bench_parameters(preset)?;
    let n = params.n();
    let level = params.max_level();
    let modup = params.modup(level, 0).clone();
    let last = params.digits_at(level) - 1;
    let modup_last = params.modup(level, last).clone();
    let moddown = params.moddown(level).clone();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|_| RuntimeError::Internal {
            what: "could not build the rayon pool",
        })?;
    let ms = |t: Option<ThreadTime>| {
        t.and_then(|t| t.try_elapsed().ok())
            .map_or(f64::NAN, |d| d.as_secs_f64() * 1e3)
    };
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    pool.install(|| {
        let mut rows = Vec::new();
        for (name, conv) in [
            (
                format!("modup {}->{}", modup.from_len(), modup.to_len()),
                modup,
            ),
            (
                format!(
                    "modup digit {last} {}->{}",
                    modup_last.from_len(),
                    modup_last.to_len()
                ),
                modup_last,
            ),
            (
                format!(
                    "moddown {}->{} centred",
                    moddown.from_len(),
                    moddown.to_len()
                ),
                moddown,
            ),
        ] {
            // Inputs below 2^40, under every prime of the chain.
            let input: Vec<u64> = (0..n * conv.from_len())
                .map(|i| (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 24)
                .collect();
            let mut out = vec![0u64; n * conv.to_len()];
            let scalar = conv.scalar_only();
            let split = conv.without_wide_ifma();
            let (mut t_scalar, mut t_simd, mut t_split) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..reps.max(1) + 1 {
                let t = ThreadTime::try_now().ok();
                scalar.convert(n, &input, out.chunks_mut(n).collect());
                t_scalar.push(ms(t));
                if conv.uses_simd() {
                    let t = ThreadTime::try_now().ok();
                    conv.convert(n, &input, out.chunks_mut(n).collect());
                    t_simd.push(ms(t));
                    let t = ThreadTime::try_now().ok();
                    split.convert(n, &input, out.chunks_mut(n).collect());
                    t_split.push(ms(t));
                }
            }
            // The first repetition warms up.
            for t in [&mut t_scalar, &mut t_simd, &mut t_split] {
                if !t.is_empty() {
                    t.remove(0);
                }
            }
            rows.push((name, median(t_scalar), median(t_simd), median(t_split)));
        }
        Ok(rows)
    })
}

/// One timed key generation of `keygen_times`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeygenRow {
    pub threads: usize,
    /// Keys made (public, evaluation and encapsulation keys, as `key_counts(..).total()` counts them).
    pub keys: u64,
    pub wall_s: f64,
    /// Process CPU time, all threads.
    pub cpu_s: f64,
}

/// Times the key generation of `fhec keygen` for `plan` (`exec::generate_keys_with`, every key dropped
/// as it is made: no serialisation, no file), `reps` times on each thread count, the thread counts
/// alternating within each repetition.
pub fn keygen_times(
    plan: &fhec_ir::plan::Plan,
    params: &Parameters,
    threads: &[usize],
    reps: usize,
) -> Result<Vec<KeygenRow>, crate::exec::ExecError> {
    let keys = crate::exec::key_counts(plan, params)?.total();
    let pools = threads
        .iter()
        .map(|&t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .map_err(|_| RuntimeError::Internal {
                    what: "could not build the rayon pool",
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut rows = Vec::new();
    for _ in 0..reps.max(1) {
        for (&t, pool) in threads.iter().zip(&pools) {
            let start = Instant::now();
            let start_cpu = cpu_time::ProcessTime::try_now().ok();
            pool.install(|| {
                crate::exec::generate_keys_with(plan, params, None, &mut |_| Ok(()), &mut |key| {
                    drop(key);
                    Ok(())
                })
            })?;
            rows.push(KeygenRow {
                threads: t,
                keys,
                wall_s: start.elapsed().as_secs_f64(),
                cpu_s: start_cpu
                    .and_then(|s| s.try_elapsed().ok())
                    .map_or(f64::NAN, |d| d.as_secs_f64()),
            });
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paired conversion bench runs its three conversions (digit 0, the top level's last digit, the
    /// centred ModDown) on every path it names: finite times wherever the path exists on this CPU.
    #[test]
    fn conversion_ab_times_every_conversion_on_every_path() {
        let rows = conversion_comparison_ab("BOOT_N16_L14", 1).unwrap();
        let names: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
        assert_eq!(names.len(), 3, "{names:?}");
        assert!(names[0].starts_with("modup ") && names[1].starts_with("modup digit 4 "));
        assert!(names[2].starts_with("moddown ") && names[2].ends_with(" centred"));
        #[cfg(target_arch = "x86_64")]
        let vector = crate::ring::avx512::available();
        #[cfg(not(target_arch = "x86_64"))]
        let vector = false;
        for (name, scalar, simd, split) in &rows {
            assert!(
                scalar.is_finite() && *scalar >= 0.0,
                "{name}: scalar {scalar}"
            );
            if vector {
                assert!(
                    simd.is_finite() && split.is_finite(),
                    "{name}: {simd} / {split}"
                );
            }
        }
    }

    #[test]
    fn merge_fills_ratios_against_single_thread_openfhe() {
        let row = |threads, ours: Option<f64>, theirs: Option<f64>| BenchRow {
            op: "rotate".into(),
            log_n: 16,
            levels: 30,
            threads,
            ours_ms: ours,
            openfhe_ms: theirs,
            ratio: None,
            ours_cpu_ms: None,
        };
        let ours = vec![row(1, Some(100.0), None), row(2, Some(55.0), None)];
        let theirs = vec![row(1, None, Some(400.0)), row(2, None, Some(300.0))];
        let merged = merge_openfhe(&ours, &theirs);
        assert_eq!(merged.len(), 2);
        assert_eq!(merged[0].ratio, Some(0.25));
        assert_eq!(merged[1].openfhe_ms, Some(400.0));
        assert_eq!(merged[1].ratio, Some(0.1375));
        let json: Vec<BenchRow> = serde_json::from_str(
            r#"[{"op":"encode","log_n":14,"levels":5,"threads":1,"openfhe_ms":2.5}]"#,
        )
        .unwrap();
        assert_eq!(merge_openfhe(&ours, &json).len(), 3);
    }
}
