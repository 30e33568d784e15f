//! The server-side evaluator. It holds only `EvaluationKeys`; nothing here accepts a `SecretKey`, and
//! the types enforce it (this does not compile):
//!
//! ```compile_fail
//! use fhec_ir::ckks_params::AllowInsecure;
//! use fhec_runtime::ckks::{Evaluator, KeyGenerator, Parameters};
//! let params = Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
//! let kg = KeyGenerator::new(&params).unwrap();
//! let eval = Evaluator::new(&params, kg.into_secret_key());
//! ```
//!
//! Every operation checks the parameters' fingerprint, levels and scales of its operands and returns a
//! `RuntimeError` on disagreement. `op` allocates a result; `op_assign` works in place.

use std::collections::BTreeMap;

use num_complex::Complex64;
use rayon::prelude::*;

use crate::ckks::encoder::reduce_f64_integer;
use crate::ckks::keys::{EvaluationKeys, SwitchingKey};
use crate::ckks::keyswitch::{
    check_key_level, decompose, decompose_permuted, key_inner_product_lifted, mod_down_rescale,
    switch_key, Decomposition,
};
use crate::ckks::params::Parameters;
use crate::ckks::{Ciphertext, Plaintext};
use crate::error::RuntimeError;
use crate::ring::automorphism::{
    galois_element_for_conjugation, galois_element_for_rotation, ntt_permutation,
};
use crate::ring::limbs::{self, Pointwise};
use crate::ring::{Form, RnsPoly, ShoupConst};

/// Relative tolerance for "equal scales": scales are products and quotients of primes and powers of two
/// in f64, so equal scales agree to about 1e-15; anything beyond 1e-9 is a real mismatch.
const SCALE_TOLERANCE: f64 = 1e-9;

#[derive(Debug)]
pub struct Evaluator {
    params: Parameters,
    keys: EvaluationKeys,
    /// NTT permutation of each Galois element we hold a key for.
    perms: BTreeMap<u64, Vec<u32>>,
}

fn scales_equal(a: f64, b: f64) -> bool {
    ((a - b) / a.max(b)).abs() <= SCALE_TOLERANCE
}

impl Evaluator {
    pub fn new(params: &Parameters, keys: EvaluationKeys) -> Result<Self, RuntimeError> {
        if keys.fingerprint != params.fingerprint() {
            return Err(RuntimeError::ForeignOperand {
                expected: params.fingerprint(),
                found: keys.fingerprint,
            });
        }
        let perms = keys
            .galois
            .keys()
            .map(|&g| (g, ntt_permutation(params.eval_exponents(), g)))
            .collect();
        Ok(Self {
            params: params.clone(),
            keys,
            perms,
        })
    }

    pub fn params(&self) -> &Parameters {
        &self.params
    }

    /// The keys back, for a server that keeps some of them in its next evaluator (a circuit phase
    /// swap keeps the keys both phases use instead of reading them again).
    pub fn into_keys(self) -> EvaluationKeys {
        self.keys
    }

    fn check_ct(&self, op: &'static str, ct: &Ciphertext) -> Result<(), RuntimeError> {
        if ct.fingerprint != self.params.fingerprint() {
            return Err(RuntimeError::ForeignOperand {
                expected: self.params.fingerprint(),
                found: ct.fingerprint,
            });
        }
        if ct
            .polys
            .iter()
            .any(|p| p.q_len() != ct.level + 1 || p.n() != self.params.n())
        {
            return Err(RuntimeError::Internal {
                what: "ciphertext limbs disagree with its level",
            });
        }
        let _ = op;
        Ok(())
    }

    fn check_pair(
        &self,
        op: &'static str,
        a: &Ciphertext,
        b_level: usize,
        b_scale: f64,
        b_slots: usize,
    ) -> Result<(), RuntimeError> {
        if a.level != b_level {
            return Err(RuntimeError::LevelMismatch {
                op,
                left: a.level,
                right: b_level,
            });
        }
        if !scales_equal(a.scale, b_scale) {
            return Err(RuntimeError::ScaleMismatch {
                op,
                left_log2: a.scale.log2(),
                right_log2: b_scale.log2(),
            });
        }
        if a.slots != b_slots {
            return Err(RuntimeError::SlotMismatch {
                op,
                left: a.slots,
                right: b_slots,
            });
        }
        Ok(())
    }

    fn check_plain(&self, pt: &Plaintext) -> Result<(), RuntimeError> {
        if pt.poly.q_len() != pt.level + 1
            || pt.poly.n() != self.params.n()
            || pt.poly.form() != Form::Ntt
        {
            return Err(RuntimeError::Internal {
                what: "plaintext limbs disagree with its level",
            });
        }
        Ok(())
    }

    fn check_degree(&self, op: &'static str, ct: &Ciphertext) -> Result<(), RuntimeError> {
        if ct.degree() != 1 {
            return Err(RuntimeError::Degree {
                op,
                degree: ct.degree(),
            });
        }
        Ok(())
    }

    // ---- additive operations ----

    pub fn add_assign(&self, a: &mut Ciphertext, b: &Ciphertext) -> Result<(), RuntimeError> {
        self.check_ct("add", a)?;
        self.check_ct("add", b)?;
        self.check_pair("add", a, b.level, b.scale, b.slots)?;
        self.combine_assign(a, b, Pointwise::Add);
        Ok(())
    }

    /// a op= b over every limb of every polynomial in one parallel loop (b of higher degree: a gets
    /// zero polynomials first).
    fn combine_assign(&self, a: &mut Ciphertext, b: &Ciphertext, op: Pointwise) {
        let ring = self.params.ring();
        while a.polys.len() < b.polys.len() {
            a.polys.push(ring.zero(a.level + 1, 0, Form::Ntt));
        }
        let count = b.polys.len();
        ring.for_each_chunk_of(&mut a.polys[..count], |k, i, w, m, x| {
            limbs::pointwise_assign(m, op, x, &b.polys[k].limb(i)[w])
        });
    }

    /// a op b into fresh (pooled) polynomials in one parallel pass; a copy and an in-place pass where the
    /// degrees differ.
    fn combine(&self, a: &Ciphertext, b: &Ciphertext, op: Pointwise) -> Ciphertext {
        if a.polys.len() != b.polys.len() {
            let mut r = a.clone();
            self.combine_assign(&mut r, b, op);
            return r;
        }
        let q_len = a.level + 1;
        let polys = self.params.ring().map_chunks_of(
            a.polys.len(),
            |_| (q_len, 0, Form::Ntt),
            |k, i, w, m, out| {
                let (x, y) = (&a.polys[k].limb(i)[w.clone()], &b.polys[k].limb(i)[w]);
                limbs::pointwise(m, op, x, y, out)
            },
        );
        Ciphertext {
            polys,
            level: a.level,
            scale: a.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        }
    }

    /// The checks of add and sub.
    fn check_additive(
        &self,
        op: &'static str,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<(), RuntimeError> {
        self.check_ct(op, a)?;
        self.check_ct(op, b)?;
        self.check_pair(op, a, b.level, b.scale, b.slots)
    }

    pub fn add(&self, a: &Ciphertext, b: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.check_additive("add", a, b)?;
        Ok(self.combine(a, b, Pointwise::Add))
    }

    pub fn sub_assign(&self, a: &mut Ciphertext, b: &Ciphertext) -> Result<(), RuntimeError> {
        self.check_additive("sub", a, b)?;
        self.combine_assign(a, b, Pointwise::Sub);
        Ok(())
    }

    pub fn sub(&self, a: &Ciphertext, b: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.check_additive("sub", a, b)?;
        Ok(self.combine(a, b, Pointwise::Sub))
    }

    pub fn neg_assign(&self, a: &mut Ciphertext) -> Result<(), RuntimeError> {
        self.check_ct("neg", a)?;
        self.params
            .ring()
            .for_each_chunk_of(&mut a.polys, |_, _, _, m, x| limbs::neg_assign(m, x));
        Ok(())
    }

    pub fn neg(&self, a: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        let mut r = a.clone();
        self.neg_assign(&mut r)?;
        Ok(r)
    }

    pub fn add_plain_assign(&self, a: &mut Ciphertext, pt: &Plaintext) -> Result<(), RuntimeError> {
        self.check_ct("add_plain", a)?;
        self.check_plain(pt)?;
        self.check_pair("add_plain", a, pt.level, pt.scale, pt.slots)?;
        self.params.ring().add_assign(&mut a.polys[0], &pt.poly);
        Ok(())
    }

    pub fn sub_plain_assign(&self, a: &mut Ciphertext, pt: &Plaintext) -> Result<(), RuntimeError> {
        self.check_ct("sub_plain", a)?;
        self.check_plain(pt)?;
        self.check_pair("sub_plain", a, pt.level, pt.scale, pt.slots)?;
        self.params.ring().sub_assign(&mut a.polys[0], &pt.poly);
        Ok(())
    }

    // ---- multiplications by plaintexts and constants ----

    /// ct * pt; the scales multiply. Levels must agree.
    pub fn mul_plain_assign(&self, a: &mut Ciphertext, pt: &Plaintext) -> Result<(), RuntimeError> {
        self.check_mul_plain(a, pt)?;
        self.params
            .ring()
            .for_each_chunk_of(&mut a.polys, |_, i, w, m, x| {
                limbs::pointwise_assign(m, Pointwise::Mul, x, &pt.poly.limb(i)[w])
            });
        a.scale *= pt.scale;
        Ok(())
    }

    pub fn mul_plain(&self, a: &Ciphertext, pt: &Plaintext) -> Result<Ciphertext, RuntimeError> {
        self.check_mul_plain(a, pt)?;
        let q_len = a.level + 1;
        let polys = self.params.ring().map_chunks_of(
            a.polys.len(),
            |_| (q_len, 0, Form::Ntt),
            |k, i, w, m, out| {
                let (x, y) = (&a.polys[k].limb(i)[w.clone()], &pt.poly.limb(i)[w]);
                limbs::pointwise(m, Pointwise::Mul, x, y, out)
            },
        );
        Ok(Ciphertext {
            polys,
            level: a.level,
            scale: a.scale * pt.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        })
    }

    /// The checks of mul_plain.
    fn check_mul_plain(&self, a: &Ciphertext, pt: &Plaintext) -> Result<(), RuntimeError> {
        self.check_ct("mul_plain", a)?;
        self.check_plain(pt)?;
        if a.level != pt.level {
            return Err(RuntimeError::LevelMismatch {
                op: "mul_plain",
                left: a.level,
                right: pt.level,
            });
        }
        if a.slots != pt.slots {
            return Err(RuntimeError::SlotMismatch {
                op: "mul_plain",
                left: a.slots,
                right: pt.slots,
            });
        }
        Ok(())
    }

    /// Multiplies by an integer; the scale is unchanged.
    pub fn mul_integer_assign(&self, a: &mut Ciphertext, k: i64) -> Result<(), RuntimeError> {
        self.check_ct("mul_integer", a)?;
        let ring = self.params.ring();
        let residues: Vec<ShoupConst> = (0..=a.level)
            .map(|i| {
                let m = ring.modulus(a.level + 1, i);
                ShoupConst::new(m, m.reduce_i64(k))
            })
            .collect();
        ring.for_each_chunk_of(&mut a.polys, |_, i, _, m, x| {
            limbs::mul_const_assign(m, x, residues[i])
        });
        Ok(())
    }

    /// The residues of round(x) mod each q_i, i <= level.
    fn constant_residues(&self, level: usize, x: f64) -> Vec<u64> {
        let ring = self.params.ring();
        (0..=level)
            .map(|i| reduce_f64_integer(ring.modulus(level + 1, i), x.round()))
            .collect()
    }

    /// X^(N/2) in NTT form over q_0..q_level: it evaluates to i in every slot.
    fn imaginary_unit(&self, level: usize) -> RnsPoly {
        let ring = self.params.ring();
        let n = self.params.n();
        let mut mono = vec![0i64; n];
        mono[n / 2] = 1;
        let mut p = ring.from_signed(&mono, level + 1, 0);
        ring.to_ntt(&mut p);
        p
    }

    /// ct * c for a complex constant c, with c rounded at `const_scale` (the result's scale is
    /// ct.scale * const_scale). The imaginary part multiplies by X^(N/2), which is i in every slot.
    pub fn mul_const_with_scale(
        &self,
        a: &Ciphertext,
        c: Complex64,
        const_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("mul_const", a)?;
        if !c.re.is_finite() || !c.im.is_finite() || !const_scale.is_finite() || const_scale < 1.0 {
            return Err(RuntimeError::BadScale {
                log2: const_scale.log2(),
            });
        }
        let ring = self.params.ring();
        let q_len = a.level + 1;
        let re: Vec<ShoupConst> = self
            .constant_residues(a.level, c.re * const_scale)
            .into_iter()
            .enumerate()
            .map(|(i, r)| ShoupConst::new(ring.modulus(q_len, i), r))
            .collect();
        let mut out = Ciphertext {
            polys: ring.map_chunks_of(
                a.polys.len(),
                |_| (q_len, 0, Form::Ntt),
                |k, i, w, m, o| limbs::mul_const(m, &a.polys[k].limb(i)[w], re[i], o),
            ),
            level: a.level,
            scale: a.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        };
        if c.im != 0.0 {
            let im = self.constant_residues(a.level, c.im * const_scale);
            let mut unit = self.imaginary_unit(a.level);
            ring.mul_rns_scalar_assign(&mut unit, &im);
            for (o, p) in out.polys.iter_mut().zip(&a.polys) {
                ring.mul_add_assign(o, p, &unit);
            }
        }
        out.scale = a.scale * const_scale;
        Ok(out)
    }

    /// ct * c, with c rounded at the scale q_level (so that the next rescale restores ct's scale exactly);
    /// at level 0, at the default scale.
    pub fn mul_const(&self, a: &Ciphertext, c: Complex64) -> Result<Ciphertext, RuntimeError> {
        let s = if a.level > 0 {
            self.params.q()[a.level] as f64
        } else {
            self.params.default_scale()
        };
        self.mul_const_with_scale(a, c, s)
    }

    pub fn mul_const_real(&self, a: &Ciphertext, c: f64) -> Result<Ciphertext, RuntimeError> {
        self.mul_const(a, Complex64::new(c, 0.0))
    }

    /// ct + c for a complex constant, encoded at ct's scale.
    pub fn add_const_assign(&self, a: &mut Ciphertext, c: Complex64) -> Result<(), RuntimeError> {
        self.check_ct("add_const", a)?;
        let ring = self.params.ring();
        let re = self.constant_residues(a.level, c.re * a.scale);
        ring.add_rns_scalar_assign(&mut a.polys[0], &re);
        if c.im != 0.0 {
            let im = self.constant_residues(a.level, c.im * a.scale);
            let mut unit = self.imaginary_unit(a.level);
            ring.mul_rns_scalar_assign(&mut unit, &im);
            ring.add_assign(&mut a.polys[0], &unit);
        }
        Ok(())
    }

    // ---- ciphertext multiplication ----

    /// The tensor product (degree 2, not relinearised); scales multiply.
    pub fn mul_no_relin(&self, a: &Ciphertext, b: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("mul", a)?;
        self.check_ct("mul", b)?;
        self.check_degree("mul", a)?;
        self.check_degree("mul", b)?;
        if a.level != b.level {
            return Err(RuntimeError::LevelMismatch {
                op: "mul",
                left: a.level,
                right: b.level,
            });
        }
        if a.slots != b.slots {
            return Err(RuntimeError::SlotMismatch {
                op: "mul",
                left: a.slots,
                right: b.slots,
            });
        }
        let ring = self.params.ring();
        let n = self.params.n();
        let q_len = a.level + 1;
        // Pooled buffers, written in full below.
        let pooled = || {
            RnsPoly::from_limbs(
                n,
                q_len,
                0,
                Form::Ntt,
                crate::ring::scratch::take(n * q_len),
            )
            .unwrap_or_else(|_| ring.zero(q_len, 0, Form::Ntt))
        };
        let (mut d0, mut d1, mut d2) = (pooled(), pooled(), pooled());
        let (a0, a1, b0, b1) = (&a.polys[0], &a.polys[1], &b.polys[0], &b.polys[1]);
        // In the chunks of the element-wise loops; one task writes a piece of a limb of all three
        // outputs, so the loop has q_len limbs' worth of tasks.
        let chunk = n / ring.pieces_per_limb(q_len);
        d0.data_mut()
            .par_chunks_mut(chunk)
            .zip(d1.data_mut().par_chunks_mut(chunk))
            .zip(d2.data_mut().par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(j, ((o0, o1), o2))| {
                let (i, w) = (j * chunk / n, j * chunk % n..j * chunk % n + o0.len());
                let m = ring.modulus(q_len, i);
                let x = [
                    &a0.limb(i)[w.clone()],
                    &a1.limb(i)[w.clone()],
                    &b0.limb(i)[w.clone()],
                    &b1.limb(i)[w],
                ];
                limbs::tensor(m, x, [o0, o1, o2]);
            });
        Ok(Ciphertext {
            polys: vec![d0, d1, d2],
            level: a.level,
            scale: a.scale * b.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        })
    }

    /// The relinearisation key, for circuits that relinearise sums of tensors themselves (EvalMod:
    /// one relinearisation per chain of products, `bootstrap::evalmod`).
    pub(crate) fn relin_key(&self) -> Result<&SwitchingKey, RuntimeError> {
        self.keys
            .relin
            .as_ref()
            .ok_or(RuntimeError::MissingGaloisKey {
                op: "relinearize",
                what: "relinearisation".into(),
            })
    }

    /// Degree 2 -> degree 1 with the relinearisation key.
    pub fn relinearize_assign(&self, a: &mut Ciphertext) -> Result<(), RuntimeError> {
        self.check_ct("relinearize", a)?;
        if a.degree() == 1 {
            return Ok(());
        }
        if a.degree() != 2 {
            return Err(RuntimeError::Degree {
                op: "relinearize",
                degree: a.degree(),
            });
        }
        let key = self.relin_key()?;
        check_key_level("relinearize", key, a.level, || "relinearisation".into())?;
        let c2 = a.polys.pop().ok_or(RuntimeError::Internal {
            what: "degree-2 ciphertext without c2",
        })?;
        let dec = decompose(&self.params, &c2);
        let (d0, d1) = switch_key(&self.params, &dec, key, None);
        let ring = self.params.ring();
        ring.add_assign(&mut a.polys[0], &d0);
        ring.add_assign(&mut a.polys[1], &d1);
        crate::ring::scratch::give(d0.into_data());
        crate::ring::scratch::give(d1.into_data());
        Ok(())
    }

    /// a * b, relinearised.
    pub fn mul(&self, a: &Ciphertext, b: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        let mut r = self.mul_no_relin(a, b)?;
        self.relinearize_assign(&mut r)?;
        Ok(r)
    }

    /// a * b, relinearised and rescaled.
    pub fn mul_relin_rescale(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
    ) -> Result<Ciphertext, RuntimeError> {
        self.mul_relin_rescale_with(a, b, None)
    }

    /// (a * b + addend), relinearised and rescaled: `addend` (degree 1, at a's level and at the product's
    /// scale a.scale * b.scale) joins the tensor product before the fused ModDown + rescale, so that a
    /// product plus a term (Chebyshev's 2 T_a T_b - T_c) pays one ModDown instead of a ModDown and a
    /// rescale of its own.
    pub fn mul_relin_rescale_add(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
        addend: &Ciphertext,
    ) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("mul_relin_rescale_add", addend)?;
        self.check_degree("mul_relin_rescale_add", addend)?;
        self.check_pair(
            "mul_relin_rescale_add",
            addend,
            a.level,
            a.scale * b.scale,
            a.slots,
        )?;
        self.mul_relin_rescale_with(a, b, Some(addend))
    }

    /// (a * b + addend), relinearised and rescaled, with the sum labelled `sum_scale` before the rescale
    /// (the result's scale is sum_scale / q_l): for the executor's fused products, whose additions keep
    /// their left operand's scale and relabel the right one, so the addend's scale may differ from
    /// a.scale * b.scale by the primes' drift. The addend must be degree 1, at a's level, over a's
    /// slots; its scale is not checked (the caller's label decides).
    pub fn mul_relin_rescale_labelled(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
        addend: Option<&Ciphertext>,
        sum_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        const OP: &str = "mul_relin_rescale_labelled";
        if let Some(d) = addend {
            self.check_ct(OP, d)?;
            self.check_degree(OP, d)?;
            if d.level != a.level {
                return Err(RuntimeError::LevelMismatch {
                    op: OP,
                    left: a.level,
                    right: d.level,
                });
            }
            if d.slots != a.slots {
                return Err(RuntimeError::SlotMismatch {
                    op: OP,
                    left: a.slots,
                    right: d.slots,
                });
            }
        }
        let mut r = self.mul_relin_rescale_with(a, b, addend)?;
        self.set_scale(&mut r, sum_scale / self.params.q()[a.level] as f64)?;
        Ok(r)
    }

    fn mul_relin_rescale_with(
        &self,
        a: &Ciphertext,
        b: &Ciphertext,
        addend: Option<&Ciphertext>,
    ) -> Result<Ciphertext, RuntimeError> {
        let mut t = self.mul_no_relin(a, b)?;
        if let Some(addend) = addend {
            self.params
                .ring()
                .for_each_chunk_of(&mut t.polys[..2], |k, i, w, m, x| {
                    limbs::pointwise_assign(m, Pointwise::Add, x, &addend.polys[k].limb(i)[w])
                });
        }
        if t.level == 0 {
            return Err(RuntimeError::LevelTooLow {
                op: "mul_relin_rescale",
                level: 0,
                needed: 1,
            });
        }
        let key = self.relin_key()?;
        check_key_level("mul_relin_rescale", key, t.level, || {
            "relinearisation".into()
        })?;
        let c2 = t.polys.pop().ok_or(RuntimeError::Internal {
            what: "tensor product without c2",
        })?;
        let dec = decompose(&self.params, &c2);
        crate::ring::scratch::give(c2.into_data());
        let (acc0, acc1) =
            key_inner_product_lifted(&self.params, &dec, key, &t.polys[0], &t.polys[1]);
        drop(dec);
        for p in t.polys.drain(..) {
            crate::ring::scratch::give(p.into_data());
        }
        let (r0, r1) = rayon::join(
            || mod_down_rescale(&self.params, acc0),
            || mod_down_rescale(&self.params, acc1),
        );
        let missing = RuntimeError::Internal {
            what: "no ModDown+rescale tables at this level",
        };
        let level = t.level;
        Ok(Ciphertext {
            polys: vec![r0.ok_or(missing.clone())?, r1.ok_or(missing)?],
            level: level - 1,
            scale: t.scale / self.params.q()[level] as f64,
            slots: t.slots,
            fingerprint: t.fingerprint,
        })
    }

    // ---- level and scale management ----

    /// Divides by the top prime q_level (rounding) and drops it; scale /= q_level.
    pub fn rescale_assign(&self, a: &mut Ciphertext) -> Result<(), RuntimeError> {
        *a = self.rescale(a)?;
        Ok(())
    }

    pub fn rescale(&self, a: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("rescale", a)?;
        if a.level == 0 {
            return Err(RuntimeError::LevelTooLow {
                op: "rescale",
                level: 0,
                needed: 1,
            });
        }
        Ok(Ciphertext {
            polys: rescale_polys(&self.params, &a.polys),
            level: a.level - 1,
            scale: a.scale / self.params.q()[a.level] as f64,
            slots: a.slots,
            fingerprint: a.fingerprint,
        })
    }

    /// Drops primes down to `level` without changing the scale.
    pub fn drop_level_assign(&self, a: &mut Ciphertext, level: usize) -> Result<(), RuntimeError> {
        self.check_ct("drop_level", a)?;
        if level > a.level {
            return Err(RuntimeError::LevelTooHigh {
                op: "drop_level",
                level,
                current: a.level,
            });
        }
        a.polys.iter_mut().for_each(|p| p.truncate_q(level + 1));
        a.level = level;
        Ok(())
    }

    pub fn drop_level(&self, a: &Ciphertext, level: usize) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("drop_level", a)?;
        if level > a.level {
            return Err(RuntimeError::LevelTooHigh {
                op: "drop_level",
                level,
                current: a.level,
            });
        }
        // Only the kept limbs are copied (in parallel, into pooled buffers).
        Ok(Ciphertext {
            polys: a.polys.iter().map(|p| p.q_prefix(level + 1)).collect(),
            level,
            scale: a.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        })
    }

    /// Declares a new scale without touching the data (the caller asserts the values are rescaled by
    /// old/new; use for scales that agree up to rounding of prime ratios).
    pub fn set_scale(&self, a: &mut Ciphertext, scale: f64) -> Result<(), RuntimeError> {
        if !scale.is_finite() || scale < 1.0 {
            return Err(RuntimeError::BadScale { log2: scale.log2() });
        }
        a.scale = scale;
        Ok(())
    }

    // ---- rotations ----

    /// The key and NTT-domain permutation held for Galois element `g`, for circuits (bootstrapping's
    /// double-hoisted linear transforms) that run their own key switching.
    pub(crate) fn galois_key(&self, g: u64) -> Option<(&SwitchingKey, &[u32])> {
        Some((self.keys.galois.get(&g)?, self.perms.get(&g)?.as_slice()))
    }

    fn galois(
        &self,
        op: &'static str,
        g: u64,
        what: impl FnOnce() -> String,
    ) -> Result<(&SwitchingKey, &[u32]), RuntimeError> {
        match (self.keys.galois.get(&g), self.perms.get(&g)) {
            (Some(k), Some(p)) => Ok((k, p.as_slice())),
            _ => Err(RuntimeError::MissingGaloisKey { op, what: what() }),
        }
    }

    fn apply_galois(
        &self,
        a: &Ciphertext,
        dec: &Decomposition,
        key: &SwitchingKey,
        perm: &[u32],
    ) -> Ciphertext {
        let (d0, d1) = switch_key(&self.params, dec, key, Some(perm));
        self.galois_result(a, d0, d1, perm)
    }

    /// One automorphism of `a` without hoisting: the image of c_1 is decomposed (the permutation applied
    /// to its q_len limbs on the way), so that the inner product reads the digits in order. (`apply_galois` permutes inside the inner
    /// product instead, 3 x 41 gathered limbs at 2^16 against 31 here: the gathers were the costliest
    /// part of the inner product.)
    fn apply_galois_single(&self, a: &Ciphertext, key: &SwitchingKey, perm: &[u32]) -> Ciphertext {
        let dec = decompose_permuted(&self.params, &a.polys[1], perm);
        let (d0, d1) = switch_key(&self.params, &dec, key, None);
        self.galois_result(a, d0, d1, perm)
    }

    /// (d_0 + automorphism of c_0, d_1): the image of `a` after its c_1 was key-switched into (d_0, d_1).
    fn galois_result(&self, a: &Ciphertext, d0: RnsPoly, d1: RnsPoly, perm: &[u32]) -> Ciphertext {
        let ring = self.params.ring();
        let mut c0 = d0;
        let src = &a.polys[0];
        ring.for_each_chunk_of(std::slice::from_mut(&mut c0), |_, i, w, m, out| {
            // The image's words w gather from all of the source limb.
            limbs::permute_add(m, src.limb(i), &perm[w], out)
        });
        Ciphertext {
            polys: vec![c0, d1],
            level: a.level,
            scale: a.scale,
            slots: a.slots,
            fingerprint: a.fingerprint,
        }
    }

    /// Rotates the slots left by k (right for negative k).
    pub fn rotate(&self, a: &Ciphertext, k: i64) -> Result<Ciphertext, RuntimeError> {
        Ok(self.rotate_hoisted(a, &[k])?.remove(0))
    }

    /// Several rotations of one ciphertext sharing one decomposition (hoisting).
    pub fn rotate_hoisted(
        &self,
        a: &Ciphertext,
        ks: &[i64],
    ) -> Result<Vec<Ciphertext>, RuntimeError> {
        self.rotate_hoisted_with(a, ks, |g| self.galois_key(g))
    }

    /// `rotate_hoisted` with the key switches one after the other (each one limb-parallel inside), for
    /// callers that already run several operations side by side (the bootstrap circuit's
    /// `rayon::join`s): there, key switches side by side only add temporaries in flight (each holds
    /// its digits' inner product and ModDown buffers) without adding threads. Same results.
    pub fn rotate_hoisted_sequential(
        &self,
        a: &Ciphertext,
        ks: &[i64],
    ) -> Result<Vec<Ciphertext>, RuntimeError> {
        self.rotate_hoisted_in(a, ks, |g| self.galois_key(g), false)
    }

    /// `rotate_hoisted` with the keys looked up by Galois element in `key_of`, for callers that hold
    /// keys the evaluator does not own (the executor's key window loads and drops plan keys).
    pub(crate) fn rotate_hoisted_with<'k>(
        &self,
        a: &Ciphertext,
        ks: &[i64],
        key_of: impl Fn(u64) -> Option<(&'k SwitchingKey, &'k [u32])>,
    ) -> Result<Vec<Ciphertext>, RuntimeError> {
        self.rotate_hoisted_in(a, ks, key_of, true)
    }

    /// The hoisted rotations, the key switches side by side if `parallel`.
    fn rotate_hoisted_in<'k>(
        &self,
        a: &Ciphertext,
        ks: &[i64],
        key_of: impl Fn(u64) -> Option<(&'k SwitchingKey, &'k [u32])>,
        parallel: bool,
    ) -> Result<Vec<Ciphertext>, RuntimeError> {
        self.check_ct("rotate", a)?;
        self.check_degree("rotate", a)?;
        let n = self.params.n();
        let keys = ks
            .iter()
            .map(|&k| {
                let g = galois_element_for_rotation(k, n);
                if g == 1 {
                    return Ok(None);
                }
                let (key, perm) = key_of(g).ok_or_else(|| RuntimeError::MissingGaloisKey {
                    op: "rotate",
                    what: format!("rotation by {k}"),
                })?;
                check_key_level("rotate", key, a.level, || format!("rotation by {k}"))?;
                Ok(Some((key, perm)))
            })
            .collect::<Result<Vec<_>, RuntimeError>>()?;
        if let [Some((key, perm))] = keys.as_slice() {
            return Ok(vec![self.apply_galois_single(a, key, perm)]);
        }
        let dec = decompose(&self.params, &a.polys[1]);
        let one = |key: Option<(&SwitchingKey, &[u32])>| match key {
            None => a.clone(),
            Some((key, perm)) => self.apply_galois(a, &dec, key, perm),
        };
        // The rotations side by side: each key switch is limb-parallel too, but at low levels its loops
        // are too short to keep both threads busy.
        Ok(if parallel {
            keys.into_par_iter().map(one).collect()
        } else {
            keys.into_iter().map(one).collect()
        })
    }

    /// Complex conjugation of every slot.
    pub fn conjugate(&self, a: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.check_ct("conjugate", a)?;
        self.check_degree("conjugate", a)?;
        let g = galois_element_for_conjugation(self.params.n());
        let (key, perm) = self.galois("conjugate", g, || "conjugation".into())?;
        check_key_level("conjugate", key, a.level, || "conjugation".into())?;
        Ok(self.apply_galois_single(a, key, perm))
    }

    /// Sum over `count` consecutive slots (a power of two): afterwards slot j holds sum_{t < count} a_{j+t}.
    /// Needs rotations by 1, 2, 4, ..., count/2.
    pub fn rotate_and_sum(&self, a: &Ciphertext, count: usize) -> Result<Ciphertext, RuntimeError> {
        if !count.is_power_of_two() {
            return Err(RuntimeError::SlotCount {
                slots: count,
                max: self.params.max_slots(),
            });
        }
        let mut acc = a.clone();
        let mut step = 1usize;
        while step < count {
            let r = self.rotate(&acc, step as i64)?;
            self.add_assign(&mut acc, &r)?;
            step <<= 1;
        }
        Ok(acc)
    }
}

/// Divides an NTT-form polynomial over q_0..q_l by q_l with rounding, leaving q_0..q_{l-1}.
pub(crate) fn rescale_poly(params: &Parameters, p: &mut RnsPoly) {
    let mut out = rescale_polys(params, std::slice::from_ref(p));
    if let Some(r) = out.pop() {
        *p = r;
    }
}

/// `rescale_poly` of several polynomials over the same q_0..q_l, into fresh (pooled) ones: the INTTs of
/// their last limbs run side by side, then every output limb of every polynomial is one task of a
/// single parallel loop (centred reduction, NTT and the division written straight into the output).
pub(crate) fn rescale_polys(params: &Parameters, polys: &[RnsPoly]) -> Vec<RnsPoly> {
    let ring = params.ring();
    let n = params.n();
    let Some(level) = polys.first().map(|p| p.q_len() - 1) else {
        return Vec::new();
    };
    let last_plan = ring.plan(level + 1, level);
    let ql = *last_plan.modulus();
    let lasts: Vec<Vec<u64>> = polys
        .par_iter()
        .map(|p| {
            let mut last = crate::ring::scratch::take(n);
            last.copy_from_slice(p.limb(level));
            last_plan.inverse(&mut last);
            last
        })
        .collect();
    let inv = params.rescale_inv(level);
    let out = ring.map_limbs_of(
        polys.len(),
        |_| (level, 0, Form::Ntt),
        |k, i, m, limb| {
            // x - [x]_{q_l} (centred) is divisible by q_l and (x - [x]_{q_l}) / q_l = round(x / q_l).
            limbs::reduce_centred(m, &ql, &lasts[k], limb);
            ring.plan(level, i).forward(limb);
            // limb = (x - limb) / q_l: the kernel works in place over its second operand.
            limbs::sub_mul_const(m, polys[k].limb(i), limb, inv[i]);
        },
    );
    for last in lasts {
        crate::ring::scratch::give(last);
    }
    out
}
