//! Hybrid key switching (Han-Ki; the RNS form of Lattigo/OpenFHE): ModUp of each digit to Q_l P, inner
//! product with the key (fused with an optional automorphism), and ModDown back to Q_l.
//!
//! Cost at N=2^16, 31 primes, dnum 3: the basis conversions dominate, then the NTTs of the extended digits.

use rayon::prelude::*;

use crate::ckks::keys::SwitchingKey;
use crate::ckks::params::Parameters;
use crate::error::RuntimeError;
use crate::ring::{limbs, scratch, Form, RnsPoly, ShoupConst};

/// Coefficients per block of the key inner product (two u128 accumulators of this size stay in L1).
const IP_BLOCK: usize = 512;

/// A polynomial at level l decomposed into digits, each extended to q_0..q_l and P, in NTT form.
#[derive(Clone, Debug)]
pub struct Decomposition {
    pub(crate) level: usize,
    pub(crate) digits: Vec<RnsPoly>,
}

impl Drop for Decomposition {
    fn drop(&mut self) {
        // The digits are the largest temporaries of a key switch: keep their buffers for the next one.
        for d in self.digits.drain(..) {
            scratch::give(d.into_data());
        }
    }
}

/// An RnsPoly over a pooled buffer of the right size (contents unspecified: the caller overwrites all).
fn pooled(n: usize, q_len: usize, p_len: usize, form: Form, data: Vec<u64>) -> RnsPoly {
    debug_assert_eq!(data.len(), n * (q_len + p_len));
    RnsPoly::from_limbs(n, q_len, p_len, form, data)
        .unwrap_or_else(|_| RnsPoly::zero(n, q_len, p_len, form))
}

/// An RnsPoly over a pooled buffer, contents unspecified.
fn pooled_uninit(n: usize, q_len: usize, p_len: usize, form: Form) -> RnsPoly {
    pooled(n, q_len, p_len, form, scratch::take(n * (q_len + p_len)))
}

/// ModUp: splits `c` (NTT form over q_0..q_l) into its digits and extends each to Q_l P.
///
/// Every pass is a parallel loop over limbs, each limb copied and transformed while it is in cache: the
/// coefficient form of `c` (copy + INTT per limb), then per digit its own limbs (copied in NTT form) and
/// the converted ones (NTT in place).
pub fn decompose(params: &Parameters, c: &RnsPoly) -> Decomposition {
    decompose_image(params, c, None)
}

/// ModUp of the automorphic image of `c` (NTT form) under the NTT permutation `perm`: the same as
/// `decompose` of the permuted polynomial, with the permutation applied where `decompose` copies `c`'s
/// limbs anyway (no separate pass over a permuted copy).
pub fn decompose_permuted(params: &Parameters, c: &RnsPoly, perm: &[u32]) -> Decomposition {
    decompose_image(params, c, Some(perm))
}

/// `decompose` of c, or of its image under `perm`.
fn decompose_image(params: &Parameters, c: &RnsPoly, perm: Option<&[u32]>) -> Decomposition {
    let ring = params.ring();
    let n = params.n();
    let q_len = c.q_len();
    let level = q_len - 1;
    let p_len = params.p().len();
    let alpha = params.alpha();
    let ranges: Vec<(usize, usize)> = (0..params.digits_at(level))
        .map(|d| (d * alpha, ((d + 1) * alpha).min(q_len)))
        .collect();
    // Every limb of every digit is written below: its own limbs (the image of c's, NTT form) in the
    // first loop, the others by the conversion and then transformed.
    let mut digits: Vec<RnsPoly> = ranges
        .iter()
        .map(|_| pooled_uninit(n, q_len, p_len, Form::Ntt))
        .collect();
    let mut coeff = pooled_uninit(n, q_len, 0, Form::Coeff);
    {
        // Limb i of the image goes to its digit's own limb i (one gather or copy from c), then from
        // there to the coefficient form (a copy and an INTT, while it is in cache).
        let mut own: Vec<&mut [u64]> = Vec::with_capacity(q_len);
        for (ext, &(lo, hi)) in digits.iter_mut().zip(&ranges) {
            own.extend(ext.data_mut()[lo * n..hi * n].chunks_mut(n));
        }
        own.into_par_iter()
            .zip(coeff.data_mut().par_chunks_mut(n))
            .enumerate()
            .for_each(|(i, (own_limb, out))| {
                match perm {
                    Some(p) => limbs::permute(c.limb(i), p, own_limb),
                    None => own_limb.copy_from_slice(c.limb(i)),
                }
                out.copy_from_slice(own_limb);
                // N times the coefficients: the conversion's constants absorb the 1/N.
                ring.plan(q_len, i).inverse_unnormalized(out);
            });
    }
    for (d, (ext, &(lo, hi))) in digits.iter_mut().zip(&ranges).enumerate() {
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
    }
    scratch::give(coeff.into_data());
    // Then limb by limb across the digits, so that the digits' transforms of one prime run back to back
    // (its twiddle tables, as large as two limbs, stay in cache).
    let mut per_limb: Vec<Vec<&mut [u64]>> = (0..q_len + p_len).map(|_| Vec::new()).collect();
    for (ext, &(lo, hi)) in digits.iter_mut().zip(&ranges) {
        for (i, limb) in ext.data_mut().chunks_mut(n).enumerate() {
            if !(lo..hi).contains(&i) {
                per_limb[i].push(limb);
            }
        }
    }
    per_limb.into_par_iter().enumerate().for_each(|(i, limbs)| {
        let plan = ring.plan(q_len, i);
        for limb in limbs {
            plan.forward(limb);
        }
    });
    Decomposition { level, digits }
}

/// Whether `key` can switch a ciphertext at `level`: a level-truncated key serves levels up to its own.
/// `what` names the key in the error ("rotation by 3", "relinearisation").
pub fn check_key_level(
    op: &'static str,
    key: &SwitchingKey,
    level: usize,
    what: impl FnOnce() -> String,
) -> Result<(), RuntimeError> {
    if level > key.max_level() {
        return Err(RuntimeError::KeyLevelTooLow {
            op,
            what: what(),
            key_level: key.max_level(),
            ct_level: level,
        });
    }
    Ok(())
}

/// sum_d digit_d * key_d over Q_l P, for both halves of the key; with `perm`, the digits are first mapped by
/// the automorphism whose NTT permutation it is. Products are summed in u128 and reduced once.
pub fn key_inner_product(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    perm: Option<&[u32]>,
) -> (RnsPoly, RnsPoly) {
    key_inner_product_with(params, dec, key, perm, true)
}

/// `key_inner_product`, on the scalar path only unless `simd` (for the paired tests and benchmarks).
pub fn key_inner_product_with(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    perm: Option<&[u32]>,
    simd: bool,
) -> (RnsPoly, RnsPoly) {
    inner_product(params, dec, key, perm, None, simd)
}

/// The key inner product plus P (t0, t1) on its q limbs, for `mod_down_rescale` (t0, t1: the tensor's
/// (d_0, d_1) over the decomposition's q limbs, NTT form): the same as `key_inner_product` followed by
/// `lift_by_p` on each half, in one pass (P t is one more term of each output's sum).
pub fn key_inner_product_lifted(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    t0: &RnsPoly,
    t1: &RnsPoly,
) -> (RnsPoly, RnsPoly) {
    key_inner_product_lifted_with(params, dec, key, t0, t1, true)
}

/// `key_inner_product_lifted`, on the scalar path only unless `simd` (for the paired tests).
pub fn key_inner_product_lifted_with(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    t0: &RnsPoly,
    t1: &RnsPoly,
    simd: bool,
) -> (RnsPoly, RnsPoly) {
    inner_product(params, dec, key, None, Some((t0, t1)), simd)
}

/// The key inner product, through `perm` if given, plus P (t0, t1) on the q limbs if `lift` is given.
fn inner_product(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    perm: Option<&[u32]>,
    lift: Option<(&RnsPoly, &RnsPoly)>,
    simd: bool,
) -> (RnsPoly, RnsPoly) {
    debug_assert!(perm.is_none() || lift.is_none());
    let p_mod_q = params.p_mod_q();
    let ring = params.ring();
    let n = params.n();
    let q_len = dec.level + 1;
    let p_len = params.p().len();
    // The key may be level-truncated: its p limbs follow its own q limbs.
    let key_q = key.max_level() + 1;
    debug_assert!(dec.level <= key.max_level() && dec.digits.len() <= key.digits());
    // Both outputs are written in full (every limb, every coefficient).
    let mut out0 = pooled_uninit(n, q_len, p_len, Form::Ntt);
    let mut out1 = pooled_uninit(n, q_len, p_len, Form::Ntt);
    let digits = dec.digits.len();
    out0.data_mut()
        .par_chunks_mut(n)
        .zip(out1.data_mut().par_chunks_mut(n))
        .enumerate()
        .for_each(|(i, (o0, o1))| {
            let m = ring.modulus(q_len, i);
            let ki = if i < q_len { i } else { key_q + (i - q_len) };
            // P t on the q limbs only (P = 0 mod the p limbs).
            let lift_i = lift
                .filter(|_| i < q_len)
                .map(|(t0, t1)| (t0.limb(i), t1.limb(i), p_mod_q[i]));
            if simd && ip_limb_simd(dec, key, ki, i, n, m.value(), perm, lift_i, o0, o1) {
                return;
            }
            // Digit, key and lifted residues are below this limb's prime: the sum stays below
            // (digits + 1) q^2.
            let q = m.value() as u128;
            let terms = digits as u128 + lift_i.is_some() as u128;
            let fast = m.can_reduce_sum(terms * q * q);
            let mut acc0 = [0u128; IP_BLOCK];
            let mut acc1 = [0u128; IP_BLOCK];
            for start in (0..n).step_by(IP_BLOCK) {
                let len = IP_BLOCK.min(n - start);
                let (acc0, acc1) = (&mut acc0[..len], &mut acc1[..len]);
                acc0.fill(0);
                acc1.fill(0);
                for d in 0..digits {
                    let x = dec.digits[d].limb(i);
                    let b = &key.b[d].data()[ki * n + start..ki * n + start + len];
                    let a = &key.a[d].data()[ki * n + start..ki * n + start + len];
                    let accs = acc0.iter_mut().zip(acc1.iter_mut()).zip(b.iter().zip(a));
                    match perm {
                        Some(p) => {
                            for (((s0, s1), (&bv, &av)), &src) in accs.zip(&p[start..start + len]) {
                                let xv = x[src as usize] as u128;
                                *s0 += xv * bv as u128;
                                *s1 += xv * av as u128;
                            }
                        }
                        None => {
                            for (((s0, s1), (&bv, &av)), &xv) in accs.zip(&x[start..start + len]) {
                                *s0 += xv as u128 * bv as u128;
                                *s1 += xv as u128 * av as u128;
                            }
                        }
                    }
                }
                if let Some((t0, t1, w)) = lift_i {
                    let ts = t0[start..start + len].iter().zip(&t1[start..start + len]);
                    for ((s0, s1), (&a, &b)) in acc0.iter_mut().zip(acc1.iter_mut()).zip(ts) {
                        *s0 += a as u128 * w as u128;
                        *s1 += b as u128 * w as u128;
                    }
                }
                if fast {
                    for (o, &v) in o0[start..start + len].iter_mut().zip(acc0.iter()) {
                        *o = m.reduce_sum(v);
                    }
                    for (o, &v) in o1[start..start + len].iter_mut().zip(acc1.iter()) {
                        *o = m.reduce_sum(v);
                    }
                } else {
                    for (o, &v) in o0[start..start + len].iter_mut().zip(acc0.iter()) {
                        *o = m.reduce_u128(v);
                    }
                    for (o, &v) in o1[start..start + len].iter_mut().zip(acc1.iter()) {
                        *o = m.reduce_u128(v);
                    }
                }
            }
        });
    (out0, out1)
}

/// One limb of the key inner product on the AVX-512 IFMA path (primes below 2^51) or the 64-bit AVX-512
/// one (below 2^60); false (nothing written) where the CPU or the sizes do not allow either.
#[cfg(target_arch = "x86_64")]
#[expect(
    clippy::too_many_arguments,
    reason = "one limb's slices and indices, called once"
)]
#[expect(
    unsafe_code,
    reason = "calls the IFMA kernel after checking the CPU and the bounds"
)]
fn ip_limb_simd(
    dec: &Decomposition,
    key: &SwitchingKey,
    ki: usize,
    i: usize,
    n: usize,
    p: u64,
    perm: Option<&[u32]>,
    lift: Option<(&[u64], &[u64], u64)>,
    o0: &mut [u64],
    o1: &mut [u64],
) -> bool {
    use crate::ring::{avx512, ifma};
    let digits = dec.digits.len();
    let terms = digits + lift.is_some() as usize;
    if !n.is_multiple_of(8) {
        return false;
    }
    let xs: Vec<&[u64]> = dec.digits.iter().map(|x| x.limb(i)).collect();
    let bs: Vec<&[u64]> = key.b[..digits].iter().map(|b| b.limb(ki)).collect();
    let as_: Vec<&[u64]> = key.a[..digits].iter().map(|a| a.limb(ki)).collect();
    if !ifma::inner_product_fits(terms, p) || !ifma::available() {
        // The 60-bit limbs (the bootstrap's EvalMod, CoeffsToSlots and special primes): 30-bit split
        // products on AVX-512 F + DQ.
        if terms > avx512::SPLIT_TERMS || !avx512::split_fits(p) || !avx512::available() {
            return false;
        }
        // SAFETY: the CPU has AVX-512 F + DQ and the bounds hold (checked above); the kernel asserts
        // the lengths.
        unsafe {
            avx512::inner_product_split_limb(
                &xs,
                &bs,
                &as_,
                perm,
                lift,
                &avx512::SplitFold::new(p),
                o0,
                o1,
            )
        };
        return true;
    }
    let consts = ifma::FoldConsts::new(p);
    // SAFETY: the CPU has IFMA (checked above); the kernels assert the lengths and the bound.
    match lift {
        Some((t0, t1, w)) => unsafe {
            ifma::inner_product_limb_lifted(&xs, &bs, &as_, t0, t1, w, &consts, o0, o1)
        },
        None => unsafe { ifma::inner_product_limb(&xs, &bs, &as_, perm, &consts, o0, o1) },
    }
    true
}

#[cfg(not(target_arch = "x86_64"))]
#[expect(clippy::too_many_arguments, reason = "mirrors the x86_64 signature")]
fn ip_limb_simd(
    _: &Decomposition,
    _: &SwitchingKey,
    _: usize,
    _: usize,
    _: usize,
    _: u64,
    _: Option<&[u32]>,
    _: Option<(&[u64], &[u64], u64)>,
    _: &mut [u64],
    _: &mut [u64],
) -> bool {
    false
}

/// ModDown: (x - ModUp(x mod P)) / P, from Q_l P to Q_l (NTT form in and out). The result lives in the
/// conversion's buffer; x's buffer goes back to the pool.
pub fn mod_down(params: &Parameters, mut x: RnsPoly) -> RnsPoly {
    let ring = params.ring();
    let n = params.n();
    let q_len = x.q_len();
    // x is consumed: its P limbs go to coefficient form in place.
    x.data_mut()[q_len * n..]
        .par_chunks_mut(n)
        .zip(ring.p_plans())
        .for_each(|(limb, plan)| plan.inverse_unnormalized(limb));
    // Written in full by the conversion.
    let mut conv = pooled_uninit(n, q_len, 0, Form::Coeff);
    params
        .moddown(q_len - 1)
        .convert(n, x.p_part(), conv.data_mut().chunks_mut(n).collect());
    let p_inv = params.p_inv_mod_q();
    conv.data_mut()
        .par_chunks_mut(n)
        .zip(x.data()[..q_len * n].par_chunks(n))
        .enumerate()
        .for_each(|(i, (ci, xi))| {
            let plan = ring.plan(q_len, i);
            plan.forward(ci);
            limbs::sub_mul_const(plan.modulus(), xi, ci, p_inv[i]);
        });
    conv.set_form(Form::Ntt);
    scratch::give(x.into_data());
    conv
}

/// Key-switches `c` (NTT form at level l) with `key`, after the automorphism `perm` if given: returns
/// (d_0, d_1) over Q_l with d_0 + d_1 s = c' s' + small, c' = c or its automorphic image. The key's max
/// level must be >= l (`check_key_level` first).
pub fn switch_key(
    params: &Parameters,
    dec: &Decomposition,
    key: &SwitchingKey,
    perm: Option<&[u32]>,
) -> (RnsPoly, RnsPoly) {
    let (a0, a1) = key_inner_product(params, dec, key, perm);
    rayon::join(|| mod_down(params, a0), || mod_down(params, a1))
}

/// ModDown and rescale in one division by P q_l, from Q_l P to Q_{l-1} (NTT form in and out): x is the key
/// inner product plus P times the part to keep (see `lift_by_p`). Saves the separate rescale's transforms.
/// The conversion is the centred (HPS) one, so this is a rounding division: a fast conversion's u P q_l
/// error would otherwise stay, undivided, at the final scale (measured: 14.8 instead of 20 bits at 2^16).
pub fn mod_down_rescale(params: &Parameters, mut x: RnsPoly) -> Option<RnsPoly> {
    let ring = params.ring();
    let n = params.n();
    let q_len = x.q_len();
    let level = q_len - 1;
    let (conv, inv) = params.moddown_rescale(level)?;
    // The special limbs q_level, P are the last limbs of x, in the converter's order; x is consumed, so
    // they go to coefficient form in place.
    x.data_mut()[level * n..]
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(j, limb)| ring.plan(q_len, level + j).inverse_unnormalized(limb));
    // Written in full by the conversion; then holds the result.
    let mut out = pooled_uninit(n, level, 0, Form::Coeff);
    conv.convert(
        n,
        &x.data()[level * n..],
        out.data_mut().chunks_mut(n).collect(),
    );
    out.data_mut()
        .par_chunks_mut(n)
        .zip(x.data()[..level * n].par_chunks(n))
        .enumerate()
        .for_each(|(i, (ci, xi))| {
            let plan = ring.plan(level, i);
            plan.forward(ci);
            limbs::sub_mul_const(plan.modulus(), xi, ci, inv[i]);
        });
    out.set_form(Form::Ntt);
    scratch::give(x.into_data());
    Some(out)
}

/// x += P * y on the q limbs of x (y over the same q limbs; P = 0 on the p limbs).
pub fn lift_by_p(params: &Parameters, x: &mut RnsPoly, y: &RnsPoly) {
    let ring = params.ring();
    let n = params.n();
    let q_len = y.q_len();
    let p_mod_q = params.p_mod_q();
    x.data_mut()[..q_len * n]
        .par_chunks_mut(n)
        .zip(y.data().par_chunks(n))
        .enumerate()
        .for_each(|(i, (xi, yi))| {
            let m = ring.modulus(q_len, i);
            limbs::mul_add_const(m, xi, yi, ShoupConst::new(m, p_mod_q[i]));
        });
}

// ---- the extended basis Q_l P (double hoisting) ----
//
// A degree-1 ciphertext (c_0, c_1) over Q_l P with c_0 + c_1 s = P x + e stands for the ciphertext of x
// over Q_l that ModDown would give. Key switching ends in Q_l P anyway, so a sum of key-switched images
// (a linear transform's rotations times plaintexts) can be formed there and brought down once
// (Bossuat-Mouchet-Troncoso-Pastoriza-Hubaux, Eurocrypt 2021: "double hoisting"). Each ModDown adds a
// rounding error of a few units: one per sum instead of one per rotation, and not multiplied by the
// plaintexts that come after it.

/// P c on the q limbs of `c` (NTT form over q_0..q_l) and 0 on the P limbs: `c` in the extended basis.
pub fn lift_to_extended(params: &Parameters, c: &RnsPoly) -> RnsPoly {
    let ring = params.ring();
    let n = params.n();
    let q_len = c.q_len();
    let p_mod_q = params.p_mod_q();
    let mut out = pooled_uninit(n, q_len, params.p().len(), Form::Ntt);
    out.data_mut()
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(i, o)| {
            if i < q_len {
                let m = ring.modulus(q_len, i);
                limbs::mul_const(m, c.limb(i), ShoupConst::new(m, p_mod_q[i]), o);
            } else {
                o.fill(0);
            }
        });
    out
}

/// The automorphic image of the ciphertext (c_0, c_1) over Q_l in the extended basis, from the hoisted
/// decomposition `dec` of c_1: (P sigma(c_0) + d_0, d_1) with (d_0, d_1) the key inner product of the
/// permuted digits, no ModDown. `lifted_c0` is `lift_to_extended(c_0)`: P sigma(c_0) = sigma(P c_0), so
/// the lift is paid once per decomposition, not per image.
pub fn hoisted_image_extended(
    params: &Parameters,
    lifted_c0: &RnsPoly,
    dec: &Decomposition,
    key: &SwitchingKey,
    perm: &[u32],
) -> (RnsPoly, RnsPoly) {
    let (mut d0, d1) = key_inner_product(params, dec, key, Some(perm));
    add_image(params, &mut d0, lifted_c0, perm, dec.level + 1);
    (d0, d1)
}

/// x += sigma(y) on the first `limbs` limbs (y and x of the same shape, NTT form).
fn add_image(params: &Parameters, x: &mut RnsPoly, y: &RnsPoly, perm: &[u32], limbs: usize) {
    let ring = params.ring();
    let n = params.n();
    let q_len = x.q_len();
    x.data_mut()[..limbs * n]
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(i, o)| limbs::permute_add(ring.modulus(q_len, i), y.limb(i), perm, o));
}

/// The automorphic image of an extended-basis ciphertext (x_0, x_1), again in the extended basis: only
/// x_1 is brought down (its ModDown feeds the key switch's ModUp), then (sigma(x_0) + d_0, d_1) with
/// (d_0, d_1) the key switch of sigma(ModDown(x_1)) before its ModDown. One ModDown instead of the four
/// of a ModDown of both halves to Q_l followed by a rotation.
pub fn rotate_extended(
    params: &Parameters,
    x0: RnsPoly,
    x1: RnsPoly,
    key: &SwitchingKey,
    perm: &[u32],
) -> (RnsPoly, RnsPoly) {
    let image = image_extended(params, &x0, x1, key, perm);
    scratch::give(x0.into_data());
    image
}

/// `rotate_extended` of (x0, x1) with x0 borrowed (x1 is consumed by its ModDown either way).
pub fn image_extended(
    params: &Parameters,
    x0: &RnsPoly,
    x1: RnsPoly,
    key: &SwitchingKey,
    perm: &[u32],
) -> (RnsPoly, RnsPoly) {
    let c1 = mod_down(params, x1);
    let dec = decompose_permuted(params, &c1, perm);
    scratch::give(c1.into_data());
    let (mut d0, d1) = key_inner_product(params, &dec, key, None);
    drop(dec);
    add_image(params, &mut d0, x0, perm, x0.limbs());
    (d0, d1)
}

/// Images multiplied and summed per batch in `Evaluator::rotate_mul_plain_sum`: bounds the extended
/// copies held at once (each 2 (l + 1 + |P|) limbs: 2 x 34 x 512 KiB = 34 MiB at the top of the 2^16
/// bootstrap chain) while keeping the products' one-reduction-per-batch sums.
const SUM_BATCH: usize = 8;

impl crate::ckks::Evaluator {
    /// sum_t rot_{k_t}(a) * pt_t, hoisted twice: one decomposition of a's c_1 serves every rotation
    /// (hoisting), the rotated copies stay in the extended basis Q_l P where they are multiplied by the
    /// plaintexts and summed, and one ModDown brings the sum down (double hoisting): two ModDowns in all
    /// instead of two per rotation, and their rounding is not multiplied by a plaintext. The plaintexts
    /// must be over Q_l P at a's level and all at one scale (`Encoder::encode_extended`); k = 0 is `a`
    /// itself. The result is at a's level with scale a.scale * pt.scale, not rescaled.
    pub fn rotate_mul_plain_sum(
        &self,
        a: &crate::ckks::Ciphertext,
        terms: &[(i64, &crate::ckks::Plaintext)],
    ) -> Result<crate::ckks::Ciphertext, RuntimeError> {
        self.rotate_mul_plain_sum_with(a, terms, |g| self.galois_key(g))
    }

    /// `rotate_mul_plain_sum` with the keys looked up by Galois element in `key_of` (for callers that
    /// hold keys the evaluator does not own, as the executor's key window).
    pub fn rotate_mul_plain_sum_with<'k>(
        &self,
        a: &crate::ckks::Ciphertext,
        terms: &[(i64, &crate::ckks::Plaintext)],
        key_of: impl Fn(u64) -> Option<(&'k SwitchingKey, &'k [u32])>,
    ) -> Result<crate::ckks::Ciphertext, RuntimeError> {
        use crate::ring::accumulate::accumulate_pair;
        use crate::ring::automorphism::galois_element_for_rotation;
        const OP: &str = "rotate, multiply and sum";
        let params = self.params();
        let n = params.n();
        let level = a.level;
        let p_len = params.p().len();
        if a.polys.len() != 2 {
            return Err(RuntimeError::Degree {
                op: OP,
                degree: a.polys.len().saturating_sub(1),
            });
        }
        if a.fingerprint != params.fingerprint()
            || a.polys.iter().any(|p| p.q_len() != level + 1 || p.n() != n)
        {
            return Err(RuntimeError::ForeignOperand {
                expected: params.fingerprint(),
                found: a.fingerprint,
            });
        }
        let Some((_, first)) = terms.first() else {
            return Err(RuntimeError::Internal {
                what: "rotate, multiply and sum of no terms",
            });
        };
        for (_, pt) in terms {
            if pt.level != level {
                return Err(RuntimeError::LevelMismatch {
                    op: OP,
                    left: level,
                    right: pt.level,
                });
            }
            if pt.scale != first.scale {
                return Err(RuntimeError::ScaleMismatch {
                    op: OP,
                    left_log2: first.scale.log2(),
                    right_log2: pt.scale.log2(),
                });
            }
            if pt.slots != a.slots {
                return Err(RuntimeError::SlotMismatch {
                    op: OP,
                    left: a.slots,
                    right: pt.slots,
                });
            }
            if pt.poly.q_len() != level + 1
                || pt.poly.p_len() != p_len
                || pt.poly.form() != Form::Ntt
            {
                return Err(RuntimeError::Internal {
                    what: "rotate, multiply and sum needs plaintexts over Q_l P \
                           (Encoder::encode_extended) at the ciphertext's level",
                });
            }
        }
        let keys = terms
            .iter()
            .map(|&(k, _)| {
                let g = galois_element_for_rotation(k, n);
                if g == 1 {
                    return Ok(None);
                }
                let (key, perm) = key_of(g).ok_or_else(|| RuntimeError::MissingGaloisKey {
                    op: OP,
                    what: format!("rotation by {k}"),
                })?;
                check_key_level(OP, key, level, || format!("rotation by {k}"))?;
                Ok(Some((key, perm)))
            })
            .collect::<Result<Vec<_>, RuntimeError>>()?;
        let lifted = (
            lift_to_extended(params, &a.polys[0]),
            lift_to_extended(params, &a.polys[1]),
        );
        let dec = keys
            .iter()
            .any(Option::is_some)
            .then(|| decompose(params, &a.polys[1]));
        let ring = params.ring();
        let mut total: Option<(RnsPoly, RnsPoly)> = None;
        for (batch, batch_keys) in terms.chunks(SUM_BATCH).zip(keys.chunks(SUM_BATCH)) {
            // The identity terms read the lifted input itself; the others their image.
            let images: Vec<Option<(RnsPoly, RnsPoly)>> = batch_keys
                .iter()
                .map(|key| match (key, dec.as_ref()) {
                    (Some((key, perm)), Some(dec)) => {
                        Some(hoisted_image_extended(params, &lifted.0, dec, key, perm))
                    }
                    _ => None,
                })
                .collect();
            let xs: Vec<&(RnsPoly, RnsPoly)> = images
                .iter()
                .map(|x| x.as_ref().unwrap_or(&lifted))
                .collect();
            let pts: Vec<&RnsPoly> = batch.iter().map(|(_, pt)| &pt.poly).collect();
            let c0: Vec<&RnsPoly> = xs.iter().map(|x| &x.0).collect();
            let c1: Vec<&RnsPoly> = xs.iter().map(|x| &x.1).collect();
            let mut o0 = pooled_uninit(n, level + 1, p_len, Form::Ntt);
            let mut o1 = pooled_uninit(n, level + 1, p_len, Form::Ntt);
            accumulate_pair(ring, &pts, &c0, &c1, level + 1, &mut o0, &mut o1, true);
            for (x0, x1) in images.into_iter().flatten() {
                scratch::give(x0.into_data());
                scratch::give(x1.into_data());
            }
            match total.as_mut() {
                None => total = Some((o0, o1)),
                Some((t0, t1)) => {
                    ring.add_assign(t0, &o0);
                    ring.add_assign(t1, &o1);
                    scratch::give(o0.into_data());
                    scratch::give(o1.into_data());
                }
            }
        }
        drop(dec);
        scratch::give(lifted.0.into_data());
        scratch::give(lifted.1.into_data());
        let (x0, x1) = total.ok_or(RuntimeError::Internal {
            what: "rotate, multiply and sum of no terms",
        })?;
        let (c0, c1) = rayon::join(|| mod_down(params, x0), || mod_down(params, x1));
        Ok(crate::ckks::Ciphertext {
            polys: vec![c0, c1],
            level,
            scale: a.scale * first.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ckks::sampling::uniform_poly;
    use crate::ckks::KeyGenerator;
    use crate::ring::automorphism::{galois_element_for_rotation, ntt_permutation};
    use fhec_ir::ckks_params::AllowInsecure;

    /// ModUp of the automorphic image equals ModUp of the permuted polynomial, limb for limb.
    #[test]
    fn decompose_permuted_is_decompose_of_the_image() {
        let params =
            Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap();
        let g = galois_element_for_rotation(5, params.n());
        let perm = ntt_permutation(params.eval_exponents(), g);
        let mut rng = crate::ckks::sampling::os_seeded_rng().unwrap();
        for level in [6, 3] {
            let c = uniform_poly(params.ring(), &mut rng, level + 1, 0);
            let mut image = c.clone();
            for i in 0..=level {
                crate::ring::automorphism::permute_ntt(c.limb(i), &perm, image.limb_mut(i));
            }
            let want = decompose(&params, &image);
            let got = decompose_permuted(&params, &c, &perm);
            assert_eq!(got.digits, want.digits, "level {level}");
        }
    }

    /// Key switching's conversions take inverse NTTs without the 1/N pass and fold it into their first
    /// constant: ModUp, ModDown and ModDown + rescale give exactly the residues of the normalised
    /// inverse NTT followed by the plain conversions (the path before session 6), at the top level and
    /// a lower one, on 40-50-bit primes and the bootstrap chain's 60-bit ones.
    #[test]
    fn conversions_without_the_inverse_normalisation_are_bit_identical() {
        use crate::ring::{BasisConverter, Form, Modulus};
        let boot = crate::bootstrap::BootstrapPreset::named(
            crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
        )
        .unwrap();
        let sets = [
            Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap(),
            Parameters::new(&boot.literal, AllowInsecure::YesForTestsOnly).unwrap(),
        ];
        let mut rng = crate::ckks::sampling::os_seeded_rng().unwrap();
        for params in sets {
            let ring = params.ring();
            let n = params.n();
            let (qm, pm) = (ring.q_moduli(), ring.p_moduli());
            let p_len = pm.len();
            for level in [params.max_level(), 2] {
                let q_len = level + 1;
                // ModUp: digits of a random c against the old recipe.
                let c = uniform_poly(ring, &mut rng, q_len, 0);
                let got = decompose(&params, &c);
                let mut coeff = c.clone();
                ring.to_coeff(&mut coeff);
                for (d, digit) in got.digits.iter().enumerate() {
                    let (lo, hi) = (d * params.alpha(), ((d + 1) * params.alpha()).min(q_len));
                    let to: Vec<Modulus> = qm[..lo]
                        .iter()
                        .chain(&qm[hi..q_len])
                        .chain(&pm)
                        .copied()
                        .collect();
                    let mut want = RnsPoly::zero(n, q_len, p_len, Form::Ntt);
                    want.data_mut()[lo * n..hi * n].copy_from_slice(&c.data()[lo * n..hi * n]);
                    let outs: Vec<&mut [u64]> = want
                        .data_mut()
                        .chunks_mut(n)
                        .enumerate()
                        .filter(|(i, _)| *i < lo || *i >= hi)
                        .map(|(_, s)| s)
                        .collect();
                    BasisConverter::new(&qm[lo..hi], &to).convert(
                        n,
                        &coeff.data()[lo * n..hi * n],
                        outs,
                    );
                    for (i, limb) in want.data_mut().chunks_mut(n).enumerate() {
                        if i < lo || i >= hi {
                            ring.plan(q_len, i).forward(limb);
                        }
                    }
                    assert_eq!(digit, &want, "ModUp digit {d}, level {level}");
                }
                // ModDown of a random x over Q_l P.
                let x = uniform_poly(ring, &mut rng, q_len, p_len);
                let got = mod_down(&params, x.clone());
                let mut p_part = x.p_part().to_vec();
                for (limb, plan) in p_part.chunks_mut(n).zip(ring.p_plans()) {
                    plan.inverse(limb);
                }
                let mut want = RnsPoly::zero(n, q_len, 0, Form::Ntt);
                BasisConverter::new_centered(&pm, &qm[..q_len]).convert(
                    n,
                    &p_part,
                    want.data_mut().chunks_mut(n).collect(),
                );
                for (i, limb) in want.data_mut().chunks_mut(n).enumerate() {
                    let plan = ring.plan(q_len, i);
                    plan.forward(limb);
                    limbs::sub_mul_const(plan.modulus(), x.limb(i), limb, params.p_inv_mod_q()[i]);
                }
                assert_eq!(got, want, "ModDown, level {level}");
                // ModDown + rescale: the special limbs q_l, P to q_0..q_{l-1}.
                let got = mod_down_rescale(&params, x.clone()).unwrap();
                let mut special = x.data()[level * n..].to_vec();
                for (j, limb) in special.chunks_mut(n).enumerate() {
                    ring.plan(q_len, level + j).inverse(limb);
                }
                let from: Vec<Modulus> = std::iter::once(qm[level])
                    .chain(pm.iter().copied())
                    .collect();
                let mut want = RnsPoly::zero(n, level, 0, Form::Ntt);
                BasisConverter::new_centered(&from, &qm[..level]).convert(
                    n,
                    &special,
                    want.data_mut().chunks_mut(n).collect(),
                );
                let inv = &params.moddown_rescale(level).unwrap().1;
                for (i, limb) in want.data_mut().chunks_mut(n).enumerate() {
                    let plan = ring.plan(level, i);
                    plan.forward(limb);
                    limbs::sub_mul_const(plan.modulus(), x.limb(i), limb, inv[i]);
                }
                assert_eq!(got, want, "ModDown + rescale, level {level}");
            }
        }
    }

    /// The vector and the scalar key inner products agree exactly, with and without the automorphism, at
    /// the top level and at a lower one (fewer digits, truncated key limbs): on 40-50-bit primes (IFMA)
    /// and on the bootstrap chain's 60-bit ones (the 64-bit AVX-512 kernel).
    #[test]
    fn simd_and_scalar_inner_products_agree() {
        let boot = crate::bootstrap::BootstrapPreset::named(
            crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
        )
        .unwrap();
        let sets = [
            (
                Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap(),
                5,
            ),
            (
                Parameters::new(&boot.literal, AllowInsecure::YesForTestsOnly).unwrap(),
                boot.literal.log_q.len() - 1,
            ),
        ];
        for (params, top) in sets {
            inner_products_agree(&params, top);
        }
    }

    fn inner_products_agree(params: &Parameters, top: usize) {
        let params = params.clone();
        let mut kg = KeyGenerator::new(&params).unwrap();
        let g = galois_element_for_rotation(3, params.n());
        let key = kg.galois_key_up_to(g, top);
        let perm = ntt_permutation(params.eval_exponents(), g);
        let mut rng = crate::ckks::sampling::os_seeded_rng().unwrap();
        for level in [top, 2] {
            let c = uniform_poly(params.ring(), &mut rng, level + 1, 0);
            let dec = decompose(&params, &c);
            for p in [None, Some(perm.as_slice())] {
                let simd = key_inner_product_with(&params, &dec, &key, p, true);
                let scalar = key_inner_product_with(&params, &dec, &key, p, false);
                assert_eq!(simd, scalar, "level {level}, automorphism {}", p.is_some());
            }
            // With P (t0, t1) summed in: both paths equal the inner product followed by lift_by_p.
            let t0 = uniform_poly(params.ring(), &mut rng, level + 1, 0);
            let t1 = uniform_poly(params.ring(), &mut rng, level + 1, 0);
            let (mut want0, mut want1) = key_inner_product_with(&params, &dec, &key, None, false);
            lift_by_p(&params, &mut want0, &t0);
            lift_by_p(&params, &mut want1, &t1);
            for simd in [true, false] {
                let got = key_inner_product_lifted_with(&params, &dec, &key, &t0, &t1, simd);
                assert_eq!(
                    got,
                    (want0.clone(), want1.clone()),
                    "level {level}, simd {simd}"
                );
            }
        }
    }
}
