//! RNS polynomials over a prefix of the q chain, optionally extended by the special primes P, and the ring
//! context that does arithmetic on them (rayon over limbs).

use rayon::prelude::*;

use crate::error::RuntimeError;
use crate::ring::limbs::{self, Pointwise};
use crate::ring::modulus::{Modulus, ShoupConst};
use crate::ring::ntt::NttPlan;
use crate::ring::scratch;

/// Whether a polynomial holds coefficients or NTT evaluations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Form {
    Coeff,
    Ntt,
}

/// A polynomial in RNS form: limbs for q_0..q_{q_len-1}, then for p_0..p_{p_len-1}, each of N words, stored
/// limb after limb in one buffer.
///
/// Large buffers come from and go back to `ring::scratch` (clone and drop): at N = 2^16 every dropped
/// ciphertext otherwise returned 16-20 MB to the allocator, and the next key switch paid fresh pages
/// (page faults and kernel zeroing, ~15% of a rotation's time in a profile).
#[derive(Debug, PartialEq, Eq)]
pub struct RnsPoly {
    n: usize,
    q_len: usize,
    p_len: usize,
    form: Form,
    data: Vec<u64>,
}

/// Buffers of at least this many words are pooled (smaller ones are cheap for the allocator).
const POOLED_WORDS: usize = 1 << 16;

/// Fewest words per task of the element-wise loops (`for_each_chunk_of`): an add of 2^10 words takes
/// ~0.3 us, about a rayon task's overhead, so pieces stay at least this long.
const MIN_CHUNK_WORDS: usize = 1 << 10;

/// Tasks per thread the element-wise loops aim for: enough that the last few tasks, which one thread
/// may finish while the other has nothing left, are a small part of the loop.
const TASKS_PER_THREAD: usize = 8;

impl Clone for RnsPoly {
    fn clone(&self) -> Self {
        let data = if self.data.len() >= POOLED_WORDS {
            let mut data = scratch::take(self.data.len());
            // Limb by limb on the threads: a serial copy of a 28-limb polynomial at 2^16 (14 MB) was a
            // serial millisecond inside every allocating evaluator op.
            copy_limbs(&mut data, &self.data, self.n);
            data
        } else {
            self.data.clone()
        };
        Self {
            n: self.n,
            q_len: self.q_len,
            p_len: self.p_len,
            form: self.form,
            data,
        }
    }
}

impl Drop for RnsPoly {
    fn drop(&mut self) {
        if self.data.capacity() >= POOLED_WORDS {
            scratch::give(std::mem::take(&mut self.data));
        }
    }
}

impl RnsPoly {
    pub fn zero(n: usize, q_len: usize, p_len: usize, form: Form) -> Self {
        Self {
            n,
            q_len,
            p_len,
            form,
            data: vec![0; n * (q_len + p_len)],
        }
    }

    pub fn from_limbs(
        n: usize,
        q_len: usize,
        p_len: usize,
        form: Form,
        data: Vec<u64>,
    ) -> Result<Self, RuntimeError> {
        if data.len() != n * (q_len + p_len) {
            return Err(RuntimeError::Internal {
                what: "RnsPoly::from_limbs: buffer size does not match the limbs",
            });
        }
        Ok(Self {
            n,
            q_len,
            p_len,
            form,
            data,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }
    pub fn q_len(&self) -> usize {
        self.q_len
    }
    pub fn p_len(&self) -> usize {
        self.p_len
    }
    pub fn limbs(&self) -> usize {
        self.q_len + self.p_len
    }
    pub fn form(&self) -> Form {
        self.form
    }
    pub fn set_form(&mut self, form: Form) {
        self.form = form;
    }
    /// The buffer, limb after limb (e.g. to hand it back to `ring::scratch`).
    pub fn into_data(mut self) -> Vec<u64> {
        std::mem::take(&mut self.data)
    }
    pub fn data(&self) -> &[u64] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [u64] {
        &mut self.data
    }
    pub fn limb(&self, i: usize) -> &[u64] {
        &self.data[i * self.n..(i + 1) * self.n]
    }
    pub fn limb_mut(&mut self, i: usize) -> &mut [u64] {
        &mut self.data[i * self.n..(i + 1) * self.n]
    }
    /// The q limbs as one slice.
    pub fn q_part(&self) -> &[u64] {
        &self.data[..self.q_len * self.n]
    }
    /// The p limbs as one slice.
    pub fn p_part(&self) -> &[u64] {
        &self.data[self.q_len * self.n..]
    }

    /// Keeps only the first `q_len` q limbs (drops the top primes) and no p limbs.
    pub fn truncate_q(&mut self, q_len: usize) {
        debug_assert!(q_len <= self.q_len);
        if self.p_len > 0 {
            self.data.drain(q_len * self.n..self.q_len * self.n);
            self.data.truncate(q_len * self.n);
        } else {
            self.data.truncate(q_len * self.n);
        }
        self.q_len = q_len;
        self.p_len = 0;
    }

    /// A copy of the first `q_len` q limbs and all the p limbs (a polynomial over Q_l P).
    pub fn q_prefix_with_p(&self, q_len: usize) -> Self {
        debug_assert!(q_len <= self.q_len);
        let mut data = Vec::with_capacity((q_len + self.p_len) * self.n);
        data.extend_from_slice(&self.data[..q_len * self.n]);
        data.extend_from_slice(self.p_part());
        Self {
            n: self.n,
            q_len,
            p_len: self.p_len,
            form: self.form,
            data,
        }
    }

    /// A copy of the first `q_len` q limbs only.
    pub fn q_prefix(&self, q_len: usize) -> Self {
        let words = q_len * self.n;
        let data = if words >= POOLED_WORDS {
            let mut data = scratch::take(words);
            copy_limbs(&mut data, &self.data[..words], self.n);
            data
        } else {
            self.data[..words].to_vec()
        };
        Self {
            n: self.n,
            q_len,
            p_len: 0,
            form: self.form,
            data,
        }
    }

    /// A polynomial over a pooled buffer whose contents are unspecified: for outputs that the caller
    /// writes in full.
    pub fn pooled_uninit(n: usize, q_len: usize, p_len: usize, form: Form) -> Self {
        let words = n * (q_len + p_len);
        Self {
            n,
            q_len,
            p_len,
            form,
            data: if words >= POOLED_WORDS {
                scratch::take(words)
            } else {
                vec![0; words]
            },
        }
    }
}

/// dst = src, limb by limb in parallel (`n` words per limb).
fn copy_limbs(dst: &mut [u64], src: &[u64], n: usize) {
    dst.par_chunks_mut(n)
        .zip(src.par_chunks(n))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// The moduli and NTT plans of a ring: the q chain and the special primes.
#[derive(Debug)]
pub struct RingContext {
    n: usize,
    q: Vec<NttPlan>,
    p: Vec<NttPlan>,
}

impl RingContext {
    pub fn new(n: usize, q: &[u64], p: &[u64]) -> Result<Self, RuntimeError> {
        let plans = |list: &[u64]| {
            list.iter()
                .map(|&m| NttPlan::new(n, m))
                .collect::<Result<Vec<_>, _>>()
        };
        Ok(Self {
            n,
            q: plans(q)?,
            p: plans(p)?,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }
    pub fn q_plans(&self) -> &[NttPlan] {
        &self.q
    }
    pub fn p_plans(&self) -> &[NttPlan] {
        &self.p
    }
    pub fn q_moduli(&self) -> Vec<Modulus> {
        self.q.iter().map(|p| *p.modulus()).collect()
    }
    pub fn p_moduli(&self) -> Vec<Modulus> {
        self.p.iter().map(|p| *p.modulus()).collect()
    }

    /// The NTT plan of limb `i` of a polynomial with `q_len` q limbs.
    #[inline]
    pub fn plan(&self, q_len: usize, i: usize) -> &NttPlan {
        if i < q_len {
            &self.q[i]
        } else {
            &self.p[i - q_len]
        }
    }

    #[inline]
    pub fn modulus(&self, q_len: usize, i: usize) -> &Modulus {
        self.plan(q_len, i).modulus()
    }

    pub fn zero(&self, q_len: usize, p_len: usize, form: Form) -> RnsPoly {
        RnsPoly::zero(self.n, q_len, p_len, form)
    }

    /// Applies `f(limb_index, plan, limb)` to every limb in parallel.
    pub fn for_each_limb(
        &self,
        a: &mut RnsPoly,
        f: impl Fn(usize, &NttPlan, &mut [u64]) + Sync + Send,
    ) {
        let q_len = a.q_len;
        a.data
            .par_chunks_mut(self.n)
            .enumerate()
            .for_each(|(i, limb)| f(i, self.plan(q_len, i), limb));
    }

    /// Applies the element-wise `f(modulus, a_words, b_words)` to the limbs of `a` and `b` pairwise (same
    /// limb layout), in the chunks of `for_each_chunk_of`.
    pub fn zip_limbs(
        &self,
        a: &mut RnsPoly,
        b: &RnsPoly,
        f: impl Fn(&Modulus, &mut [u64], &[u64]) + Sync + Send,
    ) {
        debug_assert_eq!((a.q_len, a.p_len), (b.q_len, b.p_len));
        let n = self.n;
        self.for_each_chunk_of(std::slice::from_mut(a), |_, i, words, m, x| {
            f(m, x, &b.data[i * n + words.start..i * n + words.end])
        });
    }

    /// Applies `f(poly, limb_index, modulus, limb)` to every limb of every polynomial of `polys`, in one
    /// parallel loop over all of them (a ciphertext's two polynomials give the threads twice the limbs
    /// to share: at low levels a loop per polynomial left one thread idle at each polynomial's end).
    pub fn for_each_limb_of(
        &self,
        polys: &mut [RnsPoly],
        f: impl Fn(usize, usize, &Modulus, &mut [u64]) + Sync + Send,
    ) {
        let n = self.n;
        let tasks: Vec<(usize, usize, usize, &mut [u64])> = polys
            .iter_mut()
            .enumerate()
            .flat_map(|(k, p)| {
                let q_len = p.q_len;
                p.data
                    .chunks_mut(n)
                    .enumerate()
                    .map(move |(i, limb)| (k, i, q_len, limb))
            })
            .collect();
        tasks
            .into_par_iter()
            .for_each(|(k, i, q_len, limb)| f(k, i, self.modulus(q_len, i), limb));
    }

    /// Into how many pieces the element-wise loops split each limb, for `limbs` limbs in all on the
    /// current rayon pool: whole limbs when they alone give `TASKS_PER_THREAD` tasks per thread (a
    /// ciphertext above ~8 limbs on two threads), else a power of two of pieces, each at least
    /// `MIN_CHUNK_WORDS` long.
    pub fn pieces_per_limb(&self, limbs: usize) -> usize {
        let want = TASKS_PER_THREAD * rayon::current_num_threads();
        let most = (self.n / MIN_CHUNK_WORDS).max(1);
        want.div_ceil(limbs.max(1)).next_power_of_two().min(most)
    }

    /// Applies `f(poly, limb_index, words, modulus, chunk)` to every limb of every polynomial of `polys`
    /// in one parallel loop, each limb cut into `pieces_per_limb` chunks (`chunk` holds the words
    /// `words` of limb `limb_index`). For element-wise work only (every word on its own: no NTT): at
    /// low levels a ciphertext has too few limbs to keep two threads busy (6 limbs at level 5 of
    /// BOOT_N16_L10, 12 tasks of 20-70 us).
    pub fn for_each_chunk_of(
        &self,
        polys: &mut [RnsPoly],
        f: impl Fn(usize, usize, std::ops::Range<usize>, &Modulus, &mut [u64]) + Sync + Send,
    ) {
        let n = self.n;
        let limbs: usize = polys.iter().map(RnsPoly::limbs).sum();
        let pieces = self.pieces_per_limb(limbs);
        let chunk = n / pieces;
        let tasks: Vec<(usize, usize, usize, usize, &mut [u64])> = polys
            .iter_mut()
            .enumerate()
            .flat_map(|(k, p)| {
                let q_len = p.q_len;
                p.data
                    .chunks_mut(chunk)
                    .enumerate()
                    .map(move |(j, c)| (k, j / pieces, (j % pieces) * chunk, q_len, c))
            })
            .collect();
        tasks.into_par_iter().for_each(|(k, i, start, q_len, c)| {
            let len = c.len();
            f(k, i, start..start + len, self.modulus(q_len, i), c)
        });
    }

    /// `count` pooled, uninitialised polynomials of `shape(k)` = (q_len, p_len, form), for the `map_*_of`
    /// functions to fill.
    fn pooled_outputs(
        &self,
        count: usize,
        shape: impl Fn(usize) -> (usize, usize, Form),
    ) -> Vec<RnsPoly> {
        (0..count)
            .map(|k| {
                let (q_len, p_len, form) = shape(k);
                RnsPoly::pooled_uninit(self.n, q_len, p_len, form)
            })
            .collect()
    }

    /// `map_limbs_of` for element-wise work, in the chunks of `for_each_chunk_of`.
    pub fn map_chunks_of(
        &self,
        count: usize,
        shape: impl Fn(usize) -> (usize, usize, Form),
        f: impl Fn(usize, usize, std::ops::Range<usize>, &Modulus, &mut [u64]) + Sync + Send,
    ) -> Vec<RnsPoly> {
        let mut out = self.pooled_outputs(count, shape);
        self.for_each_chunk_of(&mut out, f);
        out
    }

    /// New polynomials out_k with `shape(k)` = (q_len, p_len, form), every limb written by
    /// `f(k, limb_index, modulus, out_limb)` in one parallel loop over all of them.
    pub fn map_limbs_of(
        &self,
        count: usize,
        shape: impl Fn(usize) -> (usize, usize, Form),
        f: impl Fn(usize, usize, &Modulus, &mut [u64]) + Sync + Send,
    ) -> Vec<RnsPoly> {
        let mut out = self.pooled_outputs(count, shape);
        self.for_each_limb_of(&mut out, f);
        out
    }

    pub fn to_ntt(&self, a: &mut RnsPoly) {
        if a.form == Form::Coeff {
            self.for_each_limb(a, |_, plan, limb| plan.forward(limb));
            a.form = Form::Ntt;
        }
    }

    pub fn to_coeff(&self, a: &mut RnsPoly) {
        if a.form == Form::Ntt {
            self.for_each_limb(a, |_, plan, limb| plan.inverse(limb));
            a.form = Form::Coeff;
        }
    }

    pub fn add_assign(&self, a: &mut RnsPoly, b: &RnsPoly) {
        self.zip_limbs(a, b, |m, x, y| {
            limbs::pointwise_assign(m, Pointwise::Add, x, y)
        });
    }

    pub fn sub_assign(&self, a: &mut RnsPoly, b: &RnsPoly) {
        self.zip_limbs(a, b, |m, x, y| {
            limbs::pointwise_assign(m, Pointwise::Sub, x, y)
        });
    }

    pub fn neg_assign(&self, a: &mut RnsPoly) {
        self.for_each_chunk_of(std::slice::from_mut(a), |_, _, _, m, x| {
            limbs::neg_assign(m, x)
        });
    }

    /// Pointwise product (both in NTT form).
    pub fn mul_assign(&self, a: &mut RnsPoly, b: &RnsPoly) {
        debug_assert!(a.form == Form::Ntt && b.form == Form::Ntt);
        self.zip_limbs(a, b, |m, x, y| {
            limbs::pointwise_assign(m, Pointwise::Mul, x, y)
        });
    }

    /// a += b * c pointwise (all in NTT form).
    pub fn mul_add_assign(&self, a: &mut RnsPoly, b: &RnsPoly, c: &RnsPoly) {
        let n = self.n;
        self.for_each_chunk_of(std::slice::from_mut(a), |_, i, words, m, x| {
            let at = i * n + words.start..i * n + words.end;
            for ((x, &y), &z) in x.iter_mut().zip(&b.data[at.clone()]).zip(&c.data[at]) {
                *x = m.reduce_u128(*x as u128 + y as u128 * z as u128);
            }
        });
    }

    /// Multiplies limb i by the constant c[i] (one residue per limb).
    pub fn mul_rns_scalar_assign(&self, a: &mut RnsPoly, c: &[u64]) {
        self.for_each_chunk_of(std::slice::from_mut(a), |_, i, _, m, x| {
            limbs::mul_const_assign(m, x, ShoupConst::new(m, c[i]));
        });
    }

    /// Adds the constant c[i] to every evaluation of limb i (NTT form: adds the constant polynomial c).
    pub fn add_rns_scalar_assign(&self, a: &mut RnsPoly, c: &[u64]) {
        debug_assert_eq!(a.form, Form::Ntt);
        self.for_each_chunk_of(std::slice::from_mut(a), |_, i, _, m, x| {
            x.iter_mut().for_each(|x| *x = m.add(*x, c[i]));
        });
    }

    /// Fills a polynomial from small signed coefficients (same integers in every limb), coefficient form.
    pub fn from_signed(&self, coeffs: &[i64], q_len: usize, p_len: usize) -> RnsPoly {
        let mut a = self.zero(q_len, p_len, Form::Coeff);
        self.for_each_limb(&mut a, |_, plan, limb| {
            // Coefficients beyond `coeffs` stay zero.
            let k = coeffs.len().min(limb.len());
            limbs::reduce_signed(plan.modulus(), &coeffs[..k], &mut limb[..k])
        });
        a
    }
}
