//! The factorised special DFT of CKKS encoding as sparse diagonal matrices: CoeffsToSlots (the inverse
//! embedding, slots -> coefficients) and SlotsToCoeffs (the embedding, coefficients -> slots).
//!
//! The encoder's special FFT on n slots is a bit-reversal followed by log2(n) radix-2 butterfly stages; a
//! stage with half-block h has three nonzero diagonals (offsets 0 and ±h). Bootstrapping skips the
//! bit-reversals: CoeffsToSlots leaves the coefficients in bit-reversed order, EvalMod works slot by slot,
//! and SlotsToCoeffs takes them back in that order, so the two permutations cancel. Consecutive stages are
//! multiplied together into the chosen number of levels (more stages per level: more diagonals, fewer
//! levels).
//!
//! Slot layouts. With n = N/2 message slots ("full"), the transforms act on n slots and the real and
//! imaginary parts of the coefficients go to two ciphertexts. With n <= N/4 ("sparse"), they act on a view
//! of m = 2n slots: CoeffsToSlots writes the coefficient vector w in the first half and -i w in the second,
//! so that (x + conj x) / 2 holds Re w then Im w in one ciphertext; SlotsToCoeffs first folds the halves
//! back into Re + i Im.

use num_complex::Complex64;

use crate::bootstrap::lintrans::LinearTransform;

/// exp(2 pi i num / den).
fn root(num: u64, den: u64) -> Complex64 {
    let a = 2.0 * std::f64::consts::PI * num as f64 / den as f64;
    Complex64::new(a.cos(), a.sin())
}

/// 5^j mod `modulus` for j < count.
fn powers_of_five(count: usize, modulus: u64) -> Vec<u64> {
    let mut v = Vec::with_capacity(count);
    let mut g = 1u64;
    for _ in 0..count {
        v.push(g);
        g = g * 5 % modulus;
    }
    v
}

/// One butterfly stage of the special FFT on n slots with block length `len`, repeated with period n over
/// m slots. `inverse` selects the stage of the inverse transform (which the encoder runs with a 1/2 per
/// stage folded in here, so that the whole inverse carries the 1/n).
fn stage(m: usize, len: usize, inverse: bool) -> LinearTransform {
    let h = len / 2;
    let lenq = 4 * len as u64;
    let fives = powers_of_five(h, lenq);
    let zero = Complex64::new(0.0, 0.0);
    let one = Complex64::new(1.0, 0.0);
    let mut d0 = vec![zero; m];
    let mut dplus = vec![zero; m];
    let mut dminus = vec![zero; m];
    for s in 0..m {
        let j = s % len;
        let first_half = j < h;
        let jj = if first_half { j } else { j - h };
        if inverse {
            // u = a + b, v = (a - b) w with w = exp(-2 pi i 5^j / lenq).
            let w = root(lenq - fives[jj] % lenq, lenq) * 0.5;
            if first_half {
                d0[s] = one * 0.5;
                dplus[s] = one * 0.5;
            } else {
                dminus[s] = w;
                d0[s] = -w;
            }
        } else {
            // out = u + v w, u - v w with w = exp(2 pi i 5^j / lenq).
            let w = root(fives[jj] % lenq, lenq);
            if first_half {
                d0[s] = one;
                dplus[s] = w;
            } else {
                dminus[s] = one;
                d0[s] = -w;
            }
        }
    }
    LinearTransform::from_full_diagonals(m, [(0, d0), (h as i64, dplus), (-(h as i64), dminus)])
}

/// Splits `stages` stages into `groups` consecutive groups, the earlier groups taking the extra stages.
fn split(stages: usize, groups: usize) -> Vec<usize> {
    let groups = groups.clamp(1, stages.max(1));
    let base = stages / groups;
    let extra = stages % groups;
    (0..groups).map(|g| base + usize::from(g < extra)).collect()
}

/// The slot view the transforms act on: n message slots, m = n (full) or 2n (sparse) transform slots.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SlotLayout {
    pub slots: usize,
    pub n_ring: usize,
}

impl SlotLayout {
    pub fn is_full(&self) -> bool {
        self.slots == self.n_ring / 2
    }
    /// Slots of the transforms' view.
    pub fn view(&self) -> usize {
        if self.is_full() {
            self.slots
        } else {
            2 * self.slots
        }
    }
}

/// CoeffsToSlots as `levels` transforms, applied in order. On the slots z of a ciphertext it computes
/// `factor` * (the bit-reversed coefficient vector w of the encoder, w_i = coeff_i + i coeff_{i + N/2}),
/// in the sparse layout followed by -i * factor * w in the second half (see the module notes).
pub fn coeffs_to_slots(layout: SlotLayout, levels: usize, factor: f64) -> Vec<LinearTransform> {
    let n = layout.slots;
    let m = layout.view();
    let log_n = n.trailing_zeros() as usize;
    // Inverse stages run with block length n, n/2, ..., 2.
    let lens: Vec<usize> = (1..=log_n).rev().map(|k| 1 << k).collect();
    let mut out = Vec::new();
    let mut next = 0;
    for count in split(log_n, levels) {
        let mut t = LinearTransform::identity(m);
        for &len in &lens[next..next + count] {
            t = stage(m, len, true).after(&t);
        }
        next += count;
        out.push(t);
    }
    if out.is_empty() {
        out.push(LinearTransform::identity(m));
    }
    let last = out.len() - 1;
    let mut t = out[last].clone().scaled(Complex64::new(factor, 0.0));
    if !layout.is_full() {
        let rows: Vec<Complex64> = (0..m)
            .map(|s| {
                if s < n {
                    Complex64::new(1.0, 0.0)
                } else {
                    Complex64::new(0.0, -1.0)
                }
            })
            .collect();
        t = t.rows_scaled(&rows);
    }
    out[last] = t;
    out
}

/// SlotsToCoeffs as `levels` transforms, applied in order: from the bit-reversed coefficient vector w
/// (in the sparse layout: Re w in the first half, Im w in the second) to `factor` * the slots.
pub fn slots_to_coeffs(layout: SlotLayout, levels: usize, factor: f64) -> Vec<LinearTransform> {
    let n = layout.slots;
    let m = layout.view();
    let log_n = n.trailing_zeros() as usize;
    let lens: Vec<usize> = (1..=log_n).map(|k| 1 << k).collect();
    let mut out = Vec::new();
    let mut next = 0;
    for count in split(log_n, levels) {
        let mut t = LinearTransform::identity(m);
        for &len in &lens[next..next + count] {
            t = stage(m, len, false).after(&t);
        }
        next += count;
        out.push(t);
    }
    if out.is_empty() {
        out.push(LinearTransform::identity(m));
    }
    let mut first = out[0].clone().scaled(Complex64::new(factor, 0.0));
    if !layout.is_full() {
        // Fold [a, b] into a + i b in both halves: out[s] = x[s] + i x[s + n] (s < n),
        // out[s] = x[s - n] + i x[s] = x[s + n] + i x[s] (s >= n, indices mod 2n).
        let one = Complex64::new(1.0, 0.0);
        let i = Complex64::new(0.0, 1.0);
        let d0: Vec<Complex64> = (0..m).map(|s| if s < n { one } else { i }).collect();
        let dn: Vec<Complex64> = (0..m).map(|s| if s < n { i } else { one }).collect();
        let fold = LinearTransform::from_full_diagonals(m, [(0, d0), (n as i64, dn)]);
        first = first.after(&fold);
    }
    out[0] = first;
    out
}

/// The map to put before SlotsToCoeffs when the message slots are real (full packing): it halves the
/// constant coefficient (slot 0 in bit-reversed order). Real slots make the coefficients antisymmetric,
/// c_{N-k} = -c_k, so w_i = c_i + i c_{i+N/2} = r_i - i r_{N/2-i} is fixed by its real parts r; the
/// embedding of that w is r_0 + 2 Re(sum_{k>=1} r_k xi_j^k) = 2 Re(E(r')) with r' = r but r'_0 = r_0 / 2,
/// so SlotsToCoeffs on r' followed by y + conj(y) gives the slots from EvalMod on the real half alone.
pub fn halve_constant_coefficient(layout: SlotLayout) -> LinearTransform {
    let m = layout.view();
    let mut d = vec![Complex64::new(1.0, 0.0); m];
    d[0] = Complex64::new(0.5, 0.0);
    LinearTransform::from_full_diagonals(m, [(0, d)])
}

/// The canonical embedding by its definition, for tests and plain references: slot j of the n-slot
/// encoding of coefficient vector w (w_i = coeff_{i gap} + i coeff_{i gap + N/2}) is
/// sum_i w_i xi^{(5^j mod 4n) i}, xi = exp(2 pi i / 4n).
pub fn embedding_reference(w: &[Complex64]) -> Vec<Complex64> {
    let n = w.len();
    let four_n = 4 * n as u64;
    powers_of_five(n, four_n)
        .iter()
        .map(|&g| {
            w.iter()
                .enumerate()
                .map(|(i, &wi)| wi * root(g * i as u64 % four_n, four_n))
                .sum()
        })
        .collect()
}

/// The bit-reversal permutation of a power-of-two-length vector.
pub fn bit_reversed<T: Copy>(v: &[T]) -> Vec<T> {
    let n = v.len();
    let bits = n.trailing_zeros();
    (0..n)
        .map(|i| {
            if bits == 0 {
                v[i]
            } else {
                v[i.reverse_bits() >> (usize::BITS - bits)]
            }
        })
        .collect()
}
