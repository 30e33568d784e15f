//! NTT comparison behind the choice recorded in docs/ckks.md: tfhe-ntt vs concrete-ntt vs our Harvey NTT,
//! forward transform of one limb, median of many runs, single thread.
//!
//! Run: `cargo run --release -p fhec-runtime --bin ntt_bench`
//! `-- --limbs [BITS]` instead prints what one limb of 2^16 words costs at 40-, 50- and 60-bit primes for every
//! kernel a key switch and the evaluator run (NTT, pointwise products, tensor, the basis conversion's
//! share per output limb), on the scalar and the vector path, thread CPU time, single thread.

use std::time::Instant;

use fhec_runtime::ring::harvey::HarveyNtt;
use fhec_runtime::ring::primes::ntt_primes;

fn median_us(mut f: impl FnMut(), runs: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(|a, b| a.total_cmp(b));
    times[runs / 2]
}

/// Median thread CPU time of `f` in microseconds (one warm-up run).
fn median_cpu_us(mut f: impl FnMut(), runs: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = cpu_time::ThreadTime::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(|a, b| a.total_cmp(b));
    times[runs / 2]
}

/// `--limbs`: per-limb costs by prime size, scalar against vector.
fn limb_table() -> Result<(), Box<dyn std::error::Error>> {
    use fhec_runtime::ring::limbs::{pointwise_with, tensor_with, Pointwise};
    use fhec_runtime::ring::{BasisConverter, Modulus, NttPlan};
    let n = 1usize << 16;
    let runs = 51;
    println!("| kernel (one limb, 2^16 words) | 40-bit scalar | 40-bit vector | 50-bit scalar | 50-bit vector | 60-bit scalar | 60-bit vector |");
    println!("|---|---|---|---|---|---|---|");
    let mut rows: Vec<(String, Vec<f64>)> = Vec::new();
    let mut row = |name: &str, v: f64| match rows.iter_mut().find(|r| r.0 == name) {
        Some(r) => r.1.push(v),
        None => rows.push((name.to_string(), vec![v])),
    };
    let sizes: Vec<u32> = match std::env::args().nth(2) {
        Some(b) => vec![b.parse()?],
        None => vec![40, 50, 60],
    };
    for &bits in &sizes {
        // Six source primes and one target, all of this size: a ModUp digit of BOOT_N16_L10 (6 primes)
        // converted to one output limb.
        let primes = ntt_primes(bits, n, 7, &[])?;
        let q = primes[0];
        let m = Modulus::new(q);
        let data = |salt: u64| -> Vec<u64> {
            (0..n as u64)
                .map(|i| (i ^ salt).wrapping_mul(0x9E37_79B9_7F4A_7C15) % q)
                .collect()
        };
        let (a, b, c, d) = (data(1), data(2), data(3), data(4));
        let plan = NttPlan::new(n, q)?;
        let mut buf = a.clone();
        let fwd = median_cpu_us(|| plan.forward(&mut buf), runs);
        let inv = median_cpu_us(|| plan.inverse(&mut buf), runs);
        row("NTT forward (tfhe-ntt)", fwd);
        row("NTT forward (tfhe-ntt)", fwd);
        row("NTT inverse + 1/N", inv);
        row("NTT inverse + 1/N", inv);
        let mut out = vec![0u64; n];
        for simd in [false, true] {
            row(
                "pointwise mul",
                median_cpu_us(
                    || pointwise_with(&m, Pointwise::Mul, &a, &b, &mut out, simd),
                    runs,
                ),
            );
            row(
                "pointwise add",
                median_cpu_us(
                    || pointwise_with(&m, Pointwise::Add, &a, &b, &mut out, simd),
                    runs,
                ),
            );
            let (mut o0, mut o1, mut o2) = (vec![0u64; n], vec![0u64; n], vec![0u64; n]);
            row(
                "tensor (3 outputs)",
                median_cpu_us(
                    || tensor_with(&m, [&a, &b, &c, &d], [&mut o0, &mut o1, &mut o2], simd),
                    runs,
                ),
            );
        }
        let from: Vec<Modulus> = primes[1..].iter().map(|&p| Modulus::new(p)).collect();
        let conv = BasisConverter::new(&from, &[m]);
        let input: Vec<u64> = (0..6 * n as u64)
            .map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - bits + 1))
            .collect();
        let scalar = conv.scalar_only();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
        pool.install(|| {
            row(
                "conversion 6 -> 1 limb",
                median_cpu_us(|| scalar.convert(n, &input, vec![&mut out[..]]), runs),
            );
            row(
                "conversion 6 -> 1 limb",
                median_cpu_us(|| conv.convert(n, &input, vec![&mut out[..]]), runs),
            );
        });
    }
    for (name, v) in rows {
        let cells: Vec<String> = v.iter().map(|x| format!("{x:.0} us")).collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::args().nth(1).as_deref() == Some("--limbs") {
        return limb_table();
    }
    println!("| log_n | prime bits | tfhe-ntt fwd (us) | concrete-ntt fwd (us) | own Harvey fwd (us) | tfhe-ntt inv (us) |");
    println!("|---|---|---|---|---|---|");
    for log_n in [14u32, 16] {
        let n = 1usize << log_n;
        for bits in [40u32, 49, 59] {
            let q = ntt_primes(bits, n, 1, &[])?[0];
            let data: Vec<u64> = (0..n as u64)
                .map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) % q)
                .collect();
            let runs = if log_n == 16 { 101 } else { 301 };
            let tfhe = tfhe_ntt::prime64::Plan::try_new(n, q).ok_or("tfhe-ntt plan")?;
            let concrete = concrete_ntt::prime64::Plan::try_new(n, q).ok_or("concrete-ntt plan")?;
            let harvey = HarveyNtt::new(n, q)?;
            let mut buf = data.clone();
            let t_tfhe = median_us(|| tfhe.fwd(&mut buf), runs);
            let mut buf = data.clone();
            let t_tfhe_inv = median_us(|| tfhe.inv(&mut buf), runs);
            let mut buf = data.clone();
            let t_concrete = median_us(|| concrete.fwd(&mut buf), runs);
            let mut buf = data.clone();
            let t_harvey = median_us(
                || {
                    buf.copy_from_slice(&data);
                    harvey.forward(&mut buf)
                },
                runs,
            );
            println!("| {log_n} | {bits} | {t_tfhe:.1} | {t_concrete:.1} | {t_harvey:.1} | {t_tfhe_inv:.1} |");
        }
    }
    Ok(())
}
