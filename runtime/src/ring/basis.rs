//! Fast (approximate, HPS-style) basis conversion between RNS bases, the core of hybrid key switching.
//!
//! For x given by residues x_i mod q_i (i in the source basis Q), the conversion outputs, for each target
//! prime p_j, sum_i [x_i * (Q/q_i)^-1]_{q_i} * (Q/q_i) mod p_j = x + u*Q mod p_j with 0 <= u < |Q|. The
//! extra u*Q is harmless where it is used (ModUp multiplies by a key that is 0 mod Q, ModDown divides the
//! error by P).
//!
//! Loop shape, for speed: coefficients are cut into blocks (rayon over blocks); inside a block the scaled
//! inputs y are laid out coefficient-major so that each output residue is a short u64 x u64 -> u128 dot
//! product with one Barrett reduction at the end (lazy reduction).

use rayon::prelude::*;

use crate::ring::modulus::{Modulus, ShoupConst};

const BLOCK: usize = 128;

#[derive(Clone, Debug)]
pub struct BasisConverter {
    from: Vec<Modulus>,
    to: Vec<Modulus>,
    /// (Q/q_i)^-1 mod q_i.
    hat_inv: Vec<ShoupConst>,
    /// (Q/q_i) mod p_j, row j, column i.
    hat_mod_to: Vec<Vec<u64>>,
    /// How many products may be summed in a u128 before a reduction.
    terms_per_reduction: usize,
    /// For a centred conversion: 1/q_i, to find u = round(sum_i y_i / q_i) in f64 (HPS), so that the
    /// output is the centred x itself rather than x + u Q. Row j then has one more entry, [-Q]_{p_j}.
    inv_from: Option<Vec<f64>>,
    /// The 52-bit Shoup tables of the AVX-512 IFMA path, when this CPU has it and every prime is below
    /// 2^51 (see `ring/ifma.rs`); `None` selects the scalar path.
    simd: Option<SimdTables>,
    /// The tables of the 64-bit AVX-512 path (`ring/avx512.rs`, 30-bit split products), used where the
    /// IFMA path is not (some prime at or above 2^51, e.g. the bootstrap's 60-bit ones) and every prime is
    /// below 2^60.
    wide: Option<WideTables>,
}

/// Per target prime, the 30-bit halves of its row of `hat_mod_to` in Montgomery form and its REDC
/// constants.
#[derive(Clone, Debug)]
struct WideTables {
    rows_lo: Vec<Vec<u64>>,
    rows_hi: Vec<Vec<u64>>,
    #[cfg(target_arch = "x86_64")]
    folds: Vec<crate::ring::avx512::RedcConsts>,
    /// Per target prime, the IFMA folded dot product where it serves that target (`None`: the split
    /// product): a 40-bit target among 60-bit ones (ModUp's q limbs next to P's, ModDown into the
    /// compute primes) costs two 52-bit multiply-adds per term instead of four 32-bit products.
    #[cfg(target_arch = "x86_64")]
    ifma: Vec<Option<IfmaRow>>,
    /// Per target prime that `ifma` does not serve (60-bit ones), the IFMA wide dot product
    /// (`ifma::dot_block_wide`, over the same rows as `ifma`: y itself, or y's 52-bit halves and the
    /// high sources' tops); `None` (no IFMA, or a bound that fails): the split product. A 60-bit target
    /// of a conversion from 40-50-bit primes (ModUp's P limbs, the bootstrap's 60-bit q limbs) costs
    /// three or four 52-bit multiply-adds per term instead of four 32-bit products and four additions;
    /// from 60-bit sources (ModDown), four per row of y52 (twice as many rows) and no 30-bit split pass.
    /// Session 10.
    #[cfg(target_arch = "x86_64")]
    ifma_wide: Vec<Option<IfmaWideRow>>,
    /// The sources at or above 2^52, whose y_i = y_lo + 2^52 y_hi take two rows of the IFMA products
    /// (the other sources' y fit the 52-bit multiplier whole).
    high_sources: Vec<usize>,
    /// Per source prime below 2^51 (IFMA on this CPU): the 52-bit Shoup companion of (Q/q_i)^-1, so that
    /// y_i = x_i (Q/q_i)^-1 mod q_i is one IFMA Shoup product (`ifma::scale_block`) instead of the 64-bit
    /// one with its emulated high product; the same fully reduced y_i.
    #[cfg(target_arch = "x86_64")]
    hat_inv_shoup52: Vec<Option<u64>>,
}

/// One target's row of the IFMA folded dot product on the wide path: the constants for the rows
/// y_0 mod 2^52, .., y_(k-1) mod 2^52 (the plain row of `hat_mod_to`), then one per high source i for
/// floor(y_i / 2^52) (2^52 hat_mod_to[j][i] mod p_j), so that the sum is the same residue.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Debug)]
struct IfmaRow {
    row: Vec<u64>,
    fold: crate::ring::ifma::FoldConsts,
}

/// One target's row of the IFMA wide dot product (`ifma::dot_block_wide`): the row of `hat_mod_to` in
/// Montgomery form (w 2^64 mod p_j, as the split product's), cut into its low 52 bits and the rest.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Debug)]
struct IfmaWideRow {
    lo: Vec<u64>,
    hi: Vec<u64>,
    /// Whether the products y w_hi may reach 2^52 (the kernel's fourth multiply-add per term).
    high: bool,
}

/// Shoup companions (beta = 2^52) of the conversion constants, for `ring/ifma.rs`.
#[derive(Clone, Debug)]
struct SimdTables {
    /// floor(hat_inv_i 2^52 / q_i).
    hat_inv_shoup: Vec<u64>,
    /// Row j: floor(hat_mod_to[j][i] 2^52 / p_j), same layout as `hat_mod_to`.
    row_shoup: Vec<Vec<u64>>,
    /// ceil(log2(2 k)): the reduction steps of a k-term lazy sum.
    steps: u32,
    /// Per target prime, the constants of the folded dot product (`ifma::dot_block_fold`: two
    /// multiply-adds per term instead of three), where its bound holds for every target (k terms of
    /// products below max(q_i) p_j); `None` keeps `ifma::dot_block`.
    fold: Option<Vec<crate::ring::ifma::FoldConsts>>,
}

impl BasisConverter {
    /// The centred (exact, HPS) conversion: outputs the representative of x in (-Q/2, Q/2]. Used where the
    /// result is divided and kept at the final scale (ModDown), so that no u Q bias remains.
    pub fn new_centered(from: &[Modulus], to: &[Modulus]) -> Self {
        let mut conv = Self::new(from, to);
        for (pj, row) in conv.to.iter().zip(conv.hat_mod_to.iter_mut()) {
            let q_mod = from
                .iter()
                .fold(1u64, |acc, qk| pj.mul(acc, pj.reduce(qk.value())));
            row.push(pj.neg(q_mod));
        }
        conv.inv_from = Some(from.iter().map(|m| 1.0 / m.value() as f64).collect());
        conv.simd = conv.simd_tables();
        conv.wide = conv.wide_tables();
        conv
    }

    /// The 64-bit AVX-512 tables where the IFMA path does not serve and every prime is below 2^60.
    fn wide_tables(&self) -> Option<WideTables> {
        #[cfg(target_arch = "x86_64")]
        {
            use crate::ring::avx512;
            let fits = self
                .from
                .iter()
                .chain(&self.to)
                .all(|m| avx512::split_fits(m.value()));
            if self.simd.is_some() || !fits || !avx512::available() {
                return None;
            }
            let folds: Vec<avx512::RedcConsts> = self
                .to
                .iter()
                .map(|p| avx512::RedcConsts::new(p.value()))
                .collect();
            // The row constants in Montgomery form (w 2^64 mod p_j), so that one REDC per output gives
            // the plain residue.
            let montgomery: Vec<Vec<u64>> = self
                .hat_mod_to
                .iter()
                .zip(&folds)
                .map(|(row, k)| row.iter().map(|&w| k.to_montgomery(w)).collect())
                .collect();
            let half = |f: fn(u64) -> u64| -> Vec<Vec<u64>> {
                montgomery
                    .iter()
                    .map(|row| row.iter().map(|&w| f(w)).collect())
                    .collect()
            };
            let k = self.hat_mod_to.first().map_or(0, Vec::len);
            let high_sources: Vec<usize> = (0..self.from.len())
                .filter(|&i| self.from[i].value() >= 1 << 52)
                .collect();
            // Rows of the IFMA products: every y below 2^52 (the low halves, the quotient u <= k), or
            // the sources' own bound when none is split.
            let max_y = if high_sources.is_empty() {
                self.from
                    .iter()
                    .map(|m| m.value() - 1)
                    .max()
                    .unwrap_or(1)
                    .max(k as u64)
            } else {
                (1 << 52) - 1
            };
            let ifma_ok = crate::ring::ifma::available();
            let ifma: Vec<Option<IfmaRow>> =
                self.to
                    .iter()
                    .zip(&self.hat_mod_to)
                    .map(|(p, row)| {
                        let terms = row.len() + high_sources.len();
                        (ifma_ok && crate::ring::ifma::dot_fold_fits(terms, max_y, p.value())).then(
                            || {
                                let mut full = row.clone();
                                full.extend(high_sources.iter().map(|&i| {
                                    (((row[i] as u128) << 52) % p.value() as u128) as u64
                                }));
                                IfmaRow {
                                    row: full,
                                    fold: crate::ring::ifma::FoldConsts::new(p.value()),
                                }
                            },
                        )
                    })
                    .collect();
            let ifma_wide =
                self.to
                    .iter()
                    .zip(&self.hat_mod_to)
                    .zip(&folds)
                    .zip(&ifma)
                    .map(|(((p, plain), redc), fold)| {
                        let terms = plain.len() + high_sources.len();
                        (ifma_ok
                            && fold.is_none()
                            && crate::ring::ifma::dot_wide_fits(terms, max_y, p.value()))
                        .then(|| {
                            // The rows of y (or of y's 52-bit halves and the high sources' tops, whose
                            // constants are 2^52 w mod p_j), in Montgomery form.
                            let row: Vec<u64> = plain
                                .iter()
                                .copied()
                                .chain(high_sources.iter().map(|&i| {
                                    (((plain[i] as u128) << 52) % p.value() as u128) as u64
                                }))
                                .map(|w| redc.to_montgomery(w))
                                .collect();
                            let hi: Vec<u64> = row.iter().map(|&w| w >> 52).collect();
                            IfmaWideRow {
                                lo: row.iter().map(|&w| w & ((1 << 52) - 1)).collect(),
                                high: crate::ring::ifma::dot_wide_needs_high(
                                    max_y,
                                    hi.iter().copied().max().unwrap_or(0),
                                ),
                                hi,
                            }
                        })
                    })
                    .collect();
            Some(WideTables {
                rows_lo: half(|w| w & ((1 << 30) - 1)),
                rows_hi: half(|w| w >> 30),
                folds,
                ifma,
                ifma_wide,
                high_sources,
                hat_inv_shoup52: self
                    .from
                    .iter()
                    .zip(&self.hat_inv)
                    .map(|(q, w)| {
                        (ifma_ok && q.value() < 1 << 51)
                            .then(|| crate::ring::ifma::shoup52(w.w, q.value()))
                    })
                    .collect(),
            })
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            None
        }
    }

    /// The IFMA tables if the CPU and the primes allow the IFMA path.
    fn simd_tables(&self) -> Option<SimdTables> {
        #[cfg(target_arch = "x86_64")]
        {
            let k = self.from.len() + self.inv_from.is_some() as usize;
            let small = self
                .from
                .iter()
                .chain(&self.to)
                .all(|m| m.value() < 1 << 51);
            // The lazy sums stay below 2 k p < 2^64 (p < 2^51) for k < 2^12.
            if !small || k >= 1 << 12 || !crate::ring::ifma::available() {
                return None;
            }
            Some(SimdTables {
                hat_inv_shoup: self
                    .from
                    .iter()
                    .zip(&self.hat_inv)
                    .map(|(q, w)| crate::ring::ifma::shoup52(w.w, q.value()))
                    .collect(),
                row_shoup: self
                    .to
                    .iter()
                    .zip(&self.hat_mod_to)
                    .map(|(p, row)| {
                        row.iter()
                            .map(|&w| crate::ring::ifma::shoup52(w, p.value()))
                            .collect()
                    })
                    .collect(),
                steps: (2 * k).next_power_of_two().trailing_zeros(),
                fold: {
                    // y_i < q_i; a centred conversion's extra term u is at most k.
                    let max_y = self
                        .from
                        .iter()
                        .map(|m| m.value())
                        .max()
                        .unwrap_or(1)
                        .max(k as u64);
                    self.to
                        .iter()
                        .all(|p| crate::ring::ifma::dot_fold_fits(k, max_y, p.value()))
                        .then(|| {
                            self.to
                                .iter()
                                .map(|p| crate::ring::ifma::FoldConsts::new(p.value()))
                                .collect()
                        })
                },
            })
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            None
        }
    }

    /// Whether `convert` takes a vector path (AVX-512 IFMA, or the 64-bit AVX-512 one).
    pub fn uses_simd(&self) -> bool {
        self.simd.is_some() || self.wide.is_some()
    }

    /// The same converter restricted to the scalar path (for tests and paired benchmarks).
    pub fn scalar_only(&self) -> Self {
        Self {
            simd: None,
            wide: None,
            ..self.clone()
        }
    }

    /// The same converter with the 60-bit targets back on the 30-bit split product (the path before
    /// session 10's `ifma::dot_block_wide`), for paired benchmarks in one process; the same residues.
    pub fn without_wide_ifma(&self) -> Self {
        let mut conv = self.clone();
        #[cfg(target_arch = "x86_64")]
        if let Some(w) = conv.wide.as_mut() {
            w.ifma_wide.iter_mut().for_each(|r| *r = None);
        }
        conv
    }

    pub fn new(from: &[Modulus], to: &[Modulus]) -> Self {
        let hat_inv = from
            .iter()
            .enumerate()
            .map(|(i, qi)| {
                let hat = from
                    .iter()
                    .enumerate()
                    .filter(|&(k, _)| k != i)
                    .fold(1u64, |acc, (_, qk)| qi.mul(acc, qi.reduce(qk.value())));
                ShoupConst::new(qi, qi.inv(hat))
            })
            .collect();
        let hat_mod_to = to
            .iter()
            .map(|pj| {
                (0..from.len())
                    .map(|i| {
                        from.iter()
                            .enumerate()
                            .filter(|&(k, _)| k != i)
                            .fold(1u64, |acc, (_, qk)| pj.mul(acc, pj.reduce(qk.value())))
                    })
                    .collect()
            })
            .collect();
        let max_from = from.iter().map(|m| m.value()).max().unwrap_or(1) as u128;
        let max_to = to.iter().map(|m| m.value()).max().unwrap_or(1) as u128;
        // Accumulator holds < 2^128: (terms + 1) * max_from * max_to must fit (+1 for the carried residue).
        let terms_per_reduction = ((u128::MAX / (max_from * max_to)) as usize)
            .saturating_sub(1)
            .max(1);
        let mut conv = Self {
            from: from.to_vec(),
            to: to.to_vec(),
            hat_inv,
            hat_mod_to,
            terms_per_reduction,
            inv_from: None,
            simd: None,
            wide: None,
        };
        conv.simd = conv.simd_tables();
        conv.wide = conv.wide_tables();
        conv
    }

    /// The same conversion of inputs given times `factors[i]` mod q_i (a unit per source prime): the
    /// first step's constant (Q/q_i)^-1 becomes (Q/q_i)^-1 / factors[i], so that y_i and hence every
    /// output are those of the plain conversion of the undivided input, residue for residue. With
    /// factors = N, it takes `NttPlan::inverse_unnormalized`'s output and saves the 1/N pass.
    pub fn with_input_factors(mut self, factors: &[u64]) -> Self {
        debug_assert_eq!(factors.len(), self.from.len());
        for ((qi, w), &f) in self.from.iter().zip(self.hat_inv.iter_mut()).zip(factors) {
            *w = ShoupConst::new(qi, qi.mul(w.w, qi.inv(qi.reduce(f))));
        }
        self.simd = self.simd_tables();
        self.wide = self.wide_tables();
        self
    }

    /// How many targets the wide path serves by the IFMA wide dot product (tests: the 60-bit targets
    /// take it where IFMA exists).
    #[cfg(test)]
    fn wide_ifma_wide_targets(&self) -> usize {
        #[cfg(target_arch = "x86_64")]
        {
            self.wide
                .as_ref()
                .map_or(0, |w| w.ifma_wide.iter().filter(|r| r.is_some()).count())
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            0
        }
    }

    /// How many targets the wide path serves by the IFMA folded dot product (tests: the mixed path is
    /// taken where it should be).
    #[cfg(test)]
    fn wide_ifma_targets(&self) -> usize {
        #[cfg(target_arch = "x86_64")]
        {
            self.wide
                .as_ref()
                .map_or(0, |w| w.ifma.iter().filter(|r| r.is_some()).count())
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            0
        }
    }

    pub fn from_len(&self) -> usize {
        self.from.len()
    }
    pub fn to_len(&self) -> usize {
        self.to.len()
    }

    /// Converts `input` (the source limbs, coefficient form, one after another, N words each) into
    /// `outputs` (one slice of N words per target prime, coefficient form).
    pub fn convert(&self, n: usize, input: &[u64], outputs: Vec<&mut [u64]>) {
        debug_assert_eq!(input.len(), n * self.from.len());
        debug_assert_eq!(outputs.len(), self.to.len());
        let block = BLOCK.min(n);
        let blocks = n / block;
        let mut per_block: Vec<Vec<&mut [u64]>> = (0..blocks)
            .map(|_| Vec::with_capacity(self.to.len()))
            .collect();
        for out in outputs {
            for (b, chunk) in out.chunks_mut(block).enumerate() {
                per_block[b].push(chunk);
            }
        }
        let from_len = self.from.len();
        // Terms per output: one per source prime, plus u for a centred conversion.
        let k = from_len + self.inv_from.is_some() as usize;
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = self.simd.as_ref().filter(|_| block.is_multiple_of(8)) {
            per_block.into_par_iter().enumerate().for_each_init(
                || vec![0u64; block * k],
                |y, (b, mut outs)| self.convert_block_simd(simd, n, input, b * block, y, &mut outs),
            );
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(wide) = self.wide.as_ref().filter(|_| block.is_multiple_of(8)) {
            // y, its 30-bit halves, and (with high sources) its rows for the IFMA targets.
            let y52_len = if wide.high_sources.is_empty() {
                0
            } else {
                block * (k + wide.high_sources.len())
            };
            per_block.into_par_iter().enumerate().for_each_init(
                || {
                    (
                        vec![0u64; block * k],
                        vec![0u64; 2 * block * k],
                        vec![0u64; y52_len],
                    )
                },
                |(y, split, y52), (b, mut outs)| {
                    self.convert_block_wide(wide, n, input, b * block, y, split, y52, &mut outs)
                },
            );
            return;
        }
        per_block.into_par_iter().enumerate().for_each_init(
            || vec![0u64; block * k],
            |y, (b, mut outs)| {
                let start = b * block;
                // y[c * k + i] = x_i[c] * (Q/q_i)^-1 mod q_i.
                for (i, (qi, w)) in self.from.iter().zip(&self.hat_inv).enumerate() {
                    let xi = &input[i * n + start..i * n + start + block];
                    for (c, &x) in xi.iter().enumerate() {
                        y[c * k + i] = qi.mul_shoup(x, w.w, w.shoup);
                    }
                }
                if let Some(inv) = &self.inv_from {
                    // sum_i y_i (Q/q_i) = x + u Q with u = floor(sum_i y_i / q_i); rounding instead picks
                    // the centred x.
                    for yc in y.chunks_exact_mut(k) {
                        let frac: f64 = yc[..from_len]
                            .iter()
                            .zip(inv)
                            .map(|(&v, &r)| v as f64 * r)
                            .sum();
                        yc[from_len] = frac.round() as u64;
                    }
                }
                let max_from = self.from.iter().map(|m| m.value()).max().unwrap_or(1) as u128;
                for ((pj, row), out) in self.to.iter().zip(&self.hat_mod_to).zip(outs.iter_mut()) {
                    // Cheaper reduction when the dot product provably stays below 2^(2 bits(p_j) + 4).
                    if k <= self.terms_per_reduction
                        && pj.can_reduce_sum(
                            k as u128 * max_from.max(k as u128) * pj.value() as u128,
                        )
                    {
                        for (yc, o) in y.chunks_exact(4 * k).zip(out.chunks_exact_mut(4)) {
                            let (y0, rest) = yc.split_at(k);
                            let (y1, rest) = rest.split_at(k);
                            let (y2, y3) = rest.split_at(k);
                            let (mut a0, mut a1, mut a2, mut a3) = (0u128, 0u128, 0u128, 0u128);
                            for i in 0..k {
                                let m = row[i] as u128;
                                a0 += y0[i] as u128 * m;
                                a1 += y1[i] as u128 * m;
                                a2 += y2[i] as u128 * m;
                                a3 += y3[i] as u128 * m;
                            }
                            o[0] = pj.reduce_sum(a0);
                            o[1] = pj.reduce_sum(a1);
                            o[2] = pj.reduce_sum(a2);
                            o[3] = pj.reduce_sum(a3);
                        }
                        let done = out.len() / 4 * 4;
                        for (c, o) in out.iter_mut().enumerate().skip(done) {
                            let yc = &y[c * k..c * k + k];
                            let acc = yc
                                .iter()
                                .zip(row)
                                .fold(0u128, |acc, (&a, &m)| acc + a as u128 * m as u128);
                            *o = pj.reduce_sum(acc);
                        }
                    } else if k <= self.terms_per_reduction {
                        // Four coefficients at a time: four independent carry chains keep the multiplier busy.
                        for (yc, o) in y.chunks_exact(4 * k).zip(out.chunks_exact_mut(4)) {
                            let (y0, rest) = yc.split_at(k);
                            let (y1, rest) = rest.split_at(k);
                            let (y2, y3) = rest.split_at(k);
                            let (mut a0, mut a1, mut a2, mut a3) = (0u128, 0u128, 0u128, 0u128);
                            for i in 0..k {
                                let m = row[i] as u128;
                                a0 += y0[i] as u128 * m;
                                a1 += y1[i] as u128 * m;
                                a2 += y2[i] as u128 * m;
                                a3 += y3[i] as u128 * m;
                            }
                            o[0] = pj.reduce_u128(a0);
                            o[1] = pj.reduce_u128(a1);
                            o[2] = pj.reduce_u128(a2);
                            o[3] = pj.reduce_u128(a3);
                        }
                        let done = out.len() / 4 * 4;
                        for (c, o) in out.iter_mut().enumerate().skip(done) {
                            let yc = &y[c * k..c * k + k];
                            let acc = yc
                                .iter()
                                .zip(row)
                                .fold(0u128, |acc, (&a, &m)| acc + a as u128 * m as u128);
                            *o = pj.reduce_u128(acc);
                        }
                    } else {
                        for (c, o) in out.iter_mut().enumerate() {
                            let yc = &y[c * k..c * k + k];
                            let mut r = 0u64;
                            for (ys, ms) in yc
                                .chunks(self.terms_per_reduction)
                                .zip(row.chunks(self.terms_per_reduction))
                            {
                                let acc = ys
                                    .iter()
                                    .zip(ms)
                                    .fold(r as u128, |acc, (&a, &m)| acc + a as u128 * m as u128);
                                r = pj.reduce_u128(acc);
                            }
                            *o = r;
                        }
                    }
                }
            },
        );
    }

    /// One block of `convert` on the 64-bit AVX-512 path: y limb-major (the same residues and the same f64
    /// quotient as the scalar path), split into 30-bit halves once, then one split dot product per output
    /// limb, or for the targets the IFMA folded dot product serves (`WideTables::ifma`), that one over y
    /// itself or, with sources at or above 2^52, over `y52` (y mod 2^52, then floor(y_i / 2^52) of the
    /// high sources). Every output is the fully reduced residue either way.
    #[cfg(target_arch = "x86_64")]
    #[expect(
        unsafe_code,
        reason = "calls the AVX-512 kernels; `wide` exists only if the CPU has AVX-512 F + DQ"
    )]
    #[expect(
        clippy::too_many_arguments,
        reason = "one block's input, scratch and outputs"
    )]
    fn convert_block_wide(
        &self,
        wide: &WideTables,
        n: usize,
        input: &[u64],
        start: usize,
        y: &mut [u64],
        split: &mut [u64],
        y52: &mut [u64],
        outs: &mut [&mut [u64]],
    ) {
        use crate::ring::{avx512, ifma};
        let block = outs.first().map_or(0, |o| o.len());
        let from_len = self.from.len();
        for (i, (qi, w)) in self.from.iter().zip(&self.hat_inv).enumerate() {
            let xi = &input[i * n + start..i * n + start + block];
            if let Some(ws) = wide.hat_inv_shoup52[i] {
                // SAFETY: the companion exists only where `ifma::available()` and q_i < 2^51, so the
                // inputs (residues below q_i) fit the 52-bit multiplier; lengths match, block % 8 == 0.
                unsafe {
                    ifma::scale_block(xi, &mut y[i * block..(i + 1) * block], w.w, ws, qi.value())
                };
                continue;
            }
            // SAFETY: `wide` is built only when `avx512::available()`; lengths match, block % 8 == 0.
            unsafe {
                avx512::mul_shoup_raw(
                    xi.as_ptr(),
                    y[i * block..(i + 1) * block].as_mut_ptr(),
                    block,
                    w.w,
                    w.shoup,
                    qi.value(),
                )
            };
        }
        if let Some(inv) = &self.inv_from {
            let (ys, u) = y.split_at_mut(from_len * block);
            // SAFETY: as above.
            unsafe { avx512::round_quotient_exact(ys, inv, &mut u[..block]) };
        }
        if wide
            .ifma
            .iter()
            .zip(&wide.ifma_wide)
            .any(|(f, w)| f.is_none() && w.is_none())
        {
            // SAFETY: as above; every y is below its prime (< 2^60) or is the quotient u <= k.
            unsafe { avx512::split_rows(y, block, split) };
        }
        let ifma_rows: &[u64] = if wide.high_sources.is_empty()
            || (wide.ifma.iter().all(Option::is_none) && wide.ifma_wide.iter().all(Option::is_none))
        {
            y
        } else {
            let (low, high) = y52.split_at_mut(y.len());
            for (o, &v) in low.iter_mut().zip(y.iter()) {
                *o = v & ((1 << 52) - 1);
            }
            for (rows, &i) in high.chunks_exact_mut(block).zip(&wide.high_sources) {
                for (o, &v) in rows.iter_mut().zip(&y[i * block..(i + 1) * block]) {
                    *o = v >> 52;
                }
            }
            y52
        };
        for (((((lo, hi), fold), row), wide_row), out) in wide
            .rows_lo
            .iter()
            .zip(&wide.rows_hi)
            .zip(&wide.folds)
            .zip(&wide.ifma)
            .zip(&wide.ifma_wide)
            .zip(outs.iter_mut())
        {
            match (row, wide_row) {
                // SAFETY: `ifma` rows exist only where `ifma::available()` and `dot_fold_fits` held for
                // these terms and this bound on the rows (below 2^52); row constants below p_j.
                (Some(r), _) => unsafe { ifma::dot_block_fold(ifma_rows, &r.row, &r.fold, out) },
                // SAFETY: `ifma_wide` rows exist only where `ifma::available()` and `dot_wide_fits` held
                // for these terms and this bound on the rows (below 2^52: y itself, or y52 when some
                // source is split); `high` is set wherever y w_hi may reach 2^52; the halves are those
                // of Montgomery constants below p_j < 2^60.
                (None, Some(w)) if w.high => unsafe {
                    ifma::dot_block_wide::<true>(ifma_rows, &w.lo, &w.hi, fold, out)
                },
                // SAFETY: as above, and every y w_hi is below 2^52.
                (None, Some(w)) => unsafe {
                    ifma::dot_block_wide::<false>(ifma_rows, &w.lo, &w.hi, fold, out)
                },
                // SAFETY: as above; the rows' constants are below their target prime (< 2^60).
                (None, None) => unsafe { avx512::dot_block_split(split, lo, hi, fold, out) },
            }
        }
    }

    /// One block of `convert` on the IFMA path: y limb-major (k rows of `block` words), then one dot
    /// product per output limb.
    #[cfg(target_arch = "x86_64")]
    #[expect(
        unsafe_code,
        reason = "calls the IFMA kernels; `simd` exists only if the CPU has IFMA"
    )]
    fn convert_block_simd(
        &self,
        simd: &SimdTables,
        n: usize,
        input: &[u64],
        start: usize,
        y: &mut [u64],
        outs: &mut [&mut [u64]],
    ) {
        use crate::ring::ifma;
        let block = outs.first().map_or(0, |o| o.len());
        let from_len = self.from.len();
        for (i, ((qi, w), &ws)) in self
            .from
            .iter()
            .zip(&self.hat_inv)
            .zip(&simd.hat_inv_shoup)
            .enumerate()
        {
            let xi = &input[i * n + start..i * n + start + block];
            // SAFETY: `simd` is built only when `ifma::available()`; lengths match and block % 8 == 0.
            unsafe {
                ifma::scale_block(xi, &mut y[i * block..(i + 1) * block], w.w, ws, qi.value())
            };
        }
        if let Some(inv) = &self.inv_from {
            let (ys, u) = y.split_at_mut(from_len * block);
            // SAFETY: as above.
            unsafe { ifma::round_quotient_block(ys, inv, &mut u[..block]) };
        }
        if let Some(fold) = &simd.fold {
            for ((row, consts), out) in self.hat_mod_to.iter().zip(fold).zip(outs.iter_mut()) {
                // SAFETY: as above; `fold` exists only where `dot_fold_fits` holds for these terms.
                unsafe { ifma::dot_block_fold(y, row, consts, out) };
            }
            return;
        }
        for (((pj, row), row_shoup), out) in self
            .to
            .iter()
            .zip(&self.hat_mod_to)
            .zip(&simd.row_shoup)
            .zip(outs.iter_mut())
        {
            // SAFETY: as above; every y < 2^51 and 2 k p_j < 2^64 for p_j < 2^51 and k < 2^12.
            unsafe { ifma::dot_block(y, row, row_shoup, pj.value(), simd.steps, out) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ring::primes::ntt_primes;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        /// The IFMA path and the scalar path give the same residues, for plain and centred conversions,
        /// block lengths with and without a tail (16, 48, 256 coefficients) and 1..=18 source primes.
        /// (The centred rounding could differ only within ~2^-40 of a half, never hit by random inputs.)
        /// Up to 15 terms of 50-bit primes take the folded dot product, more take the lazy Shoup one; with
        /// 60-bit primes, more than 8 terms are summed in several split groups.
        #[test]
        fn simd_and_scalar_conversions_agree(
            seed in any::<u64>(),
            from_len in 1usize..=18,
            to_len in 1usize..=6,
            n in prop::sample::select(vec![16usize, 48, 256]),
            from_bits in prop::sample::select(vec![40u32, 50, 60]),
            to_bits in prop::sample::select(vec![40u32, 50, 60]),
        ) {
            // Source and target primes of their own sizes: 40/50-bit ones take the IFMA path, any 60-bit
            // one the 64-bit AVX-512 path (the bootstrap's chain mixes them).
            let qs: Vec<Modulus> = ntt_primes(from_bits, 256, from_len, &[])
                .unwrap()
                .into_iter()
                .map(Modulus::new)
                .collect();
            let used: Vec<u64> = qs.iter().map(|m| m.value()).collect();
            let ps: Vec<Modulus> = ntt_primes(to_bits, 256, to_len, &used)
                .unwrap()
                .into_iter()
                .map(Modulus::new)
                .collect();
            let (qs, ps) = (&qs[..], &ps[..]);
            let mut s = seed | 1;
            let input: Vec<u64> = (0..from_len * n)
                .map(|idx| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    s % qs[idx / n].value()
                })
                .collect();
            for conv in [BasisConverter::new(qs, ps), BasisConverter::new_centered(qs, ps)] {
                if !conv.uses_simd() {
                    // No IFMA on this CPU: nothing to compare (the scalar path has its own test).
                    return Ok(());
                }
                let mut simd = vec![0u64; n * ps.len()];
                conv.convert(n, &input, simd.chunks_mut(n).collect());
                let mut scalar = vec![0u64; n * ps.len()];
                conv.scalar_only().convert(n, &input, scalar.chunks_mut(n).collect());
                prop_assert_eq!(simd, scalar);
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        /// Mixed chains, as the bootstrap's (40/50-bit compute primes, 60-bit EvalMod, CoeffsToSlots and
        /// special primes): with a 60-bit prime on either side the 64-bit AVX-512 path runs, and its
        /// 40-50-bit targets take the IFMA folded dot product (over y itself, or over y's 52-bit halves
        /// when some source is 60-bit). Every residue equals the scalar path's, plain and centred, and
        /// the 40-bit targets do take the IFMA product (so that this test exercises it).
        #[test]
        fn mixed_wide_conversions_agree_with_scalar(
            seed in any::<u64>(),
            small_from in 0usize..=7,
            high_from in 0usize..=6,
            small_to in 1usize..=6,
            high_to in 0usize..=6,
            small_bits in prop::sample::select(vec![40u32, 50]),
            n in prop::sample::select(vec![16usize, 48, 256]),
        ) {
            prop_assume!(small_from + high_from > 0 && high_from + high_to > 0);
            let mut used: Vec<u64> = Vec::new();
            let mut draw = |bits: u32, count: usize| -> Vec<Modulus> {
                let ps = ntt_primes(bits, 256, count, &used).unwrap();
                used.extend(&ps);
                ps.into_iter().map(Modulus::new).collect()
            };
            // Sources and targets interleaved by size, as a chain's digits and P are.
            let (qs_small, qs_high) = (draw(small_bits, small_from), draw(60, high_from));
            let (ps_small, ps_high) = (draw(40, small_to), draw(60, high_to));
            let interleave = |a: &[Modulus], b: &[Modulus]| -> Vec<Modulus> {
                let mut out = Vec::new();
                for i in 0..a.len().max(b.len()) {
                    out.extend(a.get(i));
                    out.extend(b.get(i));
                }
                out
            };
            let qs = interleave(&qs_small, &qs_high);
            let ps = interleave(&ps_high, &ps_small);
            let mut s = seed | 1;
            let input: Vec<u64> = (0..qs.len() * n)
                .map(|idx| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    // Edge residues too: 0 and q - 1.
                    match s % 16 {
                        0 => 0,
                        1 => qs[idx / n].value() - 1,
                        _ => s % qs[idx / n].value(),
                    }
                })
                .collect();
            for conv in [BasisConverter::new(&qs, &ps), BasisConverter::new_centered(&qs, &ps)] {
                if !conv.uses_simd() || !crate::ring::ifma::available() {
                    return Ok(());
                }
                prop_assert_eq!(conv.wide_ifma_targets(), small_to, "40-bit targets on the IFMA product");
                prop_assert_eq!(conv.wide_ifma_wide_targets(), high_to, "60-bit targets on the wide IFMA product");
                let mut simd = vec![0u64; n * ps.len()];
                conv.convert(n, &input, simd.chunks_mut(n).collect());
                // The split product (the bench's reference path) gives the same residues too.
                let split_only = conv.without_wide_ifma();
                prop_assert_eq!(split_only.wide_ifma_wide_targets(), 0);
                let mut split = vec![0u64; n * ps.len()];
                split_only.convert(n, &input, split.chunks_mut(n).collect());
                prop_assert_eq!(&split, &simd);
                let mut scalar = vec![0u64; n * ps.len()];
                conv.scalar_only().convert(n, &input, scalar.chunks_mut(n).collect());
                prop_assert_eq!(simd, scalar);
            }
        }
    }

    /// `ifma::dot_block_wide` at its bounds, against u128 arithmetic: the largest 60-bit NTT primes, up
    /// to 2^11 - 1 terms of rows 2^52 - 1 (or below 2^44 without the fourth product) and constants p - 1,
    /// next to random rows and constants and an all-zero column (T = 0, the REDC's carry edge). The sum
    /// T reaches 2047 (2^52 - 1)(p - 1) < p 2^64, the kernel's bound.
    #[cfg(target_arch = "x86_64")]
    #[test]
    #[expect(
        unsafe_code,
        reason = "calls the IFMA kernel after the run-time feature check"
    )]
    fn wide_ifma_dot_product_is_exact_at_its_bound() {
        use crate::ring::{avx512::RedcConsts, ifma};
        if !ifma::available() {
            return;
        }
        let block = 40; // one pass of 32 coefficients and a tail of 8
        for p in ntt_primes(60, 256, 2, &[]).unwrap() {
            let redc = RedcConsts::new(p);
            for (terms, high) in [
                (1usize, true),
                (7, true),
                (13, false),
                (2047, true),
                (2047, false),
            ] {
                let max_y: u64 = if high { (1 << 52) - 1 } else { (1 << 44) - 1 };
                let mut s = p ^ terms as u64;
                let mut next = || {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    s
                };
                let w: Vec<u64> = (0..terms)
                    .map(|i| if i % 2 == 0 { p - 1 } else { next() % p })
                    .collect();
                let y: Vec<u64> = (0..terms * block)
                    .map(|idx| match idx % block {
                        0 => 0,
                        c if c < block / 2 => max_y,
                        _ => next() % (max_y + 1),
                    })
                    .collect();
                let wm: Vec<u64> = w.iter().map(|&x| redc.to_montgomery(x)).collect();
                let w_lo: Vec<u64> = wm.iter().map(|&x| x & ((1 << 52) - 1)).collect();
                let w_hi: Vec<u64> = wm.iter().map(|&x| x >> 52).collect();
                let needs = ifma::dot_wide_needs_high(max_y, w_hi.iter().copied().max().unwrap());
                assert!(ifma::dot_wide_fits(terms, max_y, p));
                assert!(high || !needs, "the bound without the fourth product holds");
                let mut out = vec![0u64; block];
                // SAFETY: IFMA checked above; rows below 2^52, halves of Montgomery constants below
                // p < 2^60, terms < 2^11, block % 8 == 0, and y w_hi < 2^52 where `high` is false.
                unsafe {
                    if high {
                        ifma::dot_block_wide::<true>(&y, &w_lo, &w_hi, &redc, &mut out);
                    } else {
                        ifma::dot_block_wide::<false>(&y, &w_lo, &w_hi, &redc, &mut out);
                    }
                }
                for (c, &got) in out.iter().enumerate() {
                    let want = (0..terms).fold(0u128, |acc, i| {
                        acc + y[i * block + c] as u128 * w[i] as u128
                    }) % p as u128;
                    assert_eq!(got as u128, want, "p {p}, {terms} terms, coefficient {c}");
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn conversion_is_x_plus_small_multiple_of_q(values in proptest::collection::vec(any::<u64>(), 16)) {
            let n = 16;
            // Q = 50 + 50 + 25 bits so that x < Q fits a u128 for the reference.
            let mut q_values = ntt_primes(50, n, 2, &[]).unwrap();
            q_values.extend(ntt_primes(25, n, 1, &[]).unwrap());
            let qs: Vec<Modulus> = q_values.into_iter().map(Modulus::new).collect();
            let ps: Vec<Modulus> = ntt_primes(50, n, 4, &[]).unwrap()[2..].to_vec().into_iter().map(Modulus::new).collect();
            let big_q: u128 = qs.iter().map(|m| m.value() as u128).product::<u128>();
            let xs: Vec<u128> = values.iter().map(|&v| (v as u128 * 0x9E37_79B9_7F4A_7C15u128) % big_q).collect();
            let mut input = vec![0u64; n * qs.len()];
            for (i, q) in qs.iter().enumerate() {
                for c in 0..n {
                    input[i * n + c] = (xs[c] % q.value() as u128) as u64;
                }
            }
            let mut out = vec![0u64; n * ps.len()];
            let conv = BasisConverter::new(&qs, &ps);
            conv.convert(n, &input, out.chunks_mut(n).collect());
            for (j, p) in ps.iter().enumerate() {
                for c in 0..n {
                    let got = out[j * n + c];
                    let ok = (0..=qs.len() as u128).any(|u| {
                        let v = (xs[c] % p.value() as u128 + u * (big_q % p.value() as u128)) % p.value() as u128;
                        v as u64 == got
                    });
                    prop_assert!(ok, "coefficient {} limb {}", c, j);
                }
            }
            // The centred conversion gives exactly the representative of x in (-Q/2, Q/2].
            let mut out = vec![0u64; n * ps.len()];
            BasisConverter::new_centered(&qs, &ps).convert(n, &input, out.chunks_mut(n).collect());
            for (j, p) in ps.iter().enumerate() {
                for c in 0..n {
                    let pv = p.value() as i128;
                    let centred = if xs[c] > big_q / 2 { xs[c] as i128 - big_q as i128 } else { xs[c] as i128 };
                    prop_assert_eq!(out[j * n + c] as i128, centred.rem_euclid(pv), "centred, coefficient {} limb {}", c, j);
                }
            }
        }
    }
}
