//! The file format of ciphertexts and keys: a compact little-endian binary layout.
//!
//! ```text
//! magic "FHECKKS\0" | version u16 | kind u8 | parameter fingerprint u64 | payload | checksum u64
//! ```
//! Polynomials are `q_len u32, p_len u32, form u8` and then the residues as u64, each checked to be below
//! its prime on load. Public and switching keys store the 32-byte seed of their uniform half instead of the
//! polynomial (half the size). The checksum (a word-wise FNV-1a over everything before it) turns a flipped
//! bit into an error instead of a wrong result. Loading under other parameters, a wrong kind, a newer
//! version, truncated or garbage input: each is its own `RuntimeError`.

use std::collections::BTreeMap;

use crate::bootstrap::keys::{encapsulation_ring, SparseSwitchKey};
use crate::ckks::keys::{EvaluationKeys, PublicKey, SecretKey, SwitchingKey};
use crate::ckks::params::Parameters;
use crate::ckks::sampling::uniform_poly_from_seed;
use crate::ckks::Ciphertext;
use crate::error::RuntimeError;
use crate::ring::{Form, RingContext, RnsPoly};

const MAGIC: &[u8; 8] = b"FHECKKS\0";
/// Bumped on any layout change; readers refuse other versions, except that the kinds whose layout did not
/// change since `FIRST_READABLE` still load.
///
/// Version 2: switching keys carry their max level (level-truncated keys). Ciphertexts, public and secret
/// keys are laid out as in version 1.
/// Version 3: the same layout, but the seeded uniform halves of public, switching and encapsulation
/// keys expand with ChaCha12, one stream per limb (`sampling::uniform_poly_from_seed`), where versions
/// 1-2 drew them from ChaCha20, one stream per polynomial: an older key's seed would expand to another
/// polynomial, so those kinds are refused below version 3. Ciphertexts and secret keys carry no seed and
/// still load from version 1.
pub const FORMAT_VERSION: u16 = 3;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
enum Kind {
    Ciphertext = 1,
    PublicKey = 2,
    EvaluationKeys = 3,
    SecretKey = 4,
    EncapsulationKeys = 5,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Ciphertext => "ciphertext",
            Kind::PublicKey => "public key",
            Kind::EvaluationKeys => "evaluation keys",
            Kind::SecretKey => "secret key",
            Kind::EncapsulationKeys => "bootstrapping (encapsulation) keys",
        }
    }
    /// The oldest format version whose layout of this kind this build still reads.
    fn first_readable_version(self) -> u16 {
        match self {
            Kind::Ciphertext | Kind::SecretKey => 1,
            Kind::PublicKey | Kind::EvaluationKeys | Kind::EncapsulationKeys => 3,
        }
    }

    /// Why a file of this kind at `version` (below `first_readable_version`) cannot be read.
    fn unreadable_because(self, version: u16) -> &'static str {
        match version {
            1 => {
                "predates level-truncated switching keys (version 2) and expands its seeded halves \
                  with ChaCha20 (version 3 uses ChaCha12 per limb)"
            }
            _ => {
                "expands its seeded uniform halves with ChaCha20 per polynomial (version 3 uses \
                  ChaCha12 per limb, so its seeds would give other keys)"
            }
        }
    }
    fn from_u8(b: u8) -> Option<Self> {
        [
            Kind::Ciphertext,
            Kind::PublicKey,
            Kind::EvaluationKeys,
            Kind::SecretKey,
            Kind::EncapsulationKeys,
        ]
        .into_iter()
        .find(|k| *k as u8 == b)
    }
}

fn checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        let mut w = [0u8; 8];
        w.copy_from_slice(c);
        h = (h ^ u64::from_le_bytes(w)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    for &b in chunks.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    fn new(kind: Kind, fingerprint: u64, capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity + 32);
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        buf.push(kind as u8);
        buf.extend_from_slice(&fingerprint.to_le_bytes());
        Self { buf }
    }
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn bytes(&mut self, v: &[u8]) {
        self.buf.extend_from_slice(v);
    }
    fn poly(&mut self, p: &RnsPoly) {
        self.u32(p.q_len() as u32);
        self.u32(p.p_len() as u32);
        self.u8(match p.form() {
            Form::Coeff => 0,
            Form::Ntt => 1,
        });
        self.buf.reserve(p.data().len() * 8);
        for &x in p.data() {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn finish(mut self) -> Vec<u8> {
        let sum = checksum(&self.buf);
        self.u64(sum);
        self.buf
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    offset: usize,
    kind: &'static str,
}

impl<'a> Reader<'a> {
    /// Checks magic, version, kind, fingerprint and checksum; positions after the header.
    fn open(bytes: &'a [u8], kind: Kind, params: &Parameters) -> Result<Self, RuntimeError> {
        let r = Self::open_unchecked(bytes, kind, params)?;
        match Self::checksum_error(bytes, kind) {
            Some(e) => Err(e),
            None => Ok(r),
        }
    }

    /// The checksum's verdict on a file whose header `open_unchecked` accepted: None when it holds.
    fn checksum_error(bytes: &[u8], kind: Kind) -> Option<RuntimeError> {
        let mut sum = [0u8; 8];
        sum.copy_from_slice(&bytes[bytes.len() - 8..]);
        // A cut-off file also fails here; say which is likelier.
        (u64::from_le_bytes(sum) != checksum(&bytes[..bytes.len() - 8])).then(|| {
            RuntimeError::Corrupt {
                kind: kind.name(),
                offset: bytes.len() - 8,
                what: "checksum mismatch: the file is truncated or was modified".into(),
            }
        })
    }

    /// `open` without the checksum (magic, version, kind and fingerprint checked; at least a header and
    /// a checksum's bytes): for a caller that checks `checksum_error` itself before using what it read.
    fn open_unchecked(
        bytes: &'a [u8],
        kind: Kind,
        params: &Parameters,
    ) -> Result<Self, RuntimeError> {
        let name = kind.name();
        let header = MAGIC.len() + 2 + 1 + 8;
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(RuntimeError::BadMagic { kind: name });
        }
        if bytes.len() < header + 8 {
            return Err(RuntimeError::Truncated {
                kind: name,
                offset: bytes.len(),
                needed: header + 8 - bytes.len(),
            });
        }
        let mut r = Reader {
            bytes: &bytes[..bytes.len() - 8],
            offset: MAGIC.len(),
            kind: name,
        };
        let version = u16::from_le_bytes([bytes[8], bytes[9]]);
        r.offset += 2;
        // Older versions are read where this kind's layout has not changed since (checked after the kind).
        if version == 0 || version > FORMAT_VERSION {
            return Err(RuntimeError::UnsupportedVersion {
                kind: name,
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let found_kind = r.u8()?;
        if found_kind != kind as u8 {
            let found = Kind::from_u8(found_kind).map_or_else(
                || format!("unknown kind {found_kind}"),
                |k| k.name().to_string(),
            );
            return Err(RuntimeError::WrongKind {
                expected: name,
                found,
            });
        }
        if version < kind.first_readable_version() {
            return Err(RuntimeError::Corrupt {
                kind: name,
                offset: 8,
                what: format!(
                    "format version {version} {}; this fhec reads {name} files of version {} and \
                     later: regenerate the keys (`fhec keygen`)",
                    kind.unreadable_because(version),
                    kind.first_readable_version()
                ),
            });
        }
        let fingerprint = r.u64()?;
        if fingerprint != params.fingerprint() {
            return Err(RuntimeError::ParamsMismatch {
                kind: name,
                expected: params.fingerprint(),
                found: fingerprint,
            });
        }
        Ok(r)
    }

    fn take(&mut self, len: usize) -> Result<&'a [u8], RuntimeError> {
        if self.bytes.len() - self.offset < len {
            return Err(RuntimeError::Truncated {
                kind: self.kind,
                offset: self.offset,
                needed: len - (self.bytes.len() - self.offset),
            });
        }
        let s = &self.bytes[self.offset..self.offset + len];
        self.offset += len;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, RuntimeError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, RuntimeError> {
        let mut b = [0u8; 4];
        b.copy_from_slice(self.take(4)?);
        Ok(u32::from_le_bytes(b))
    }
    fn u64(&mut self) -> Result<u64, RuntimeError> {
        let mut b = [0u8; 8];
        b.copy_from_slice(self.take(8)?);
        Ok(u64::from_le_bytes(b))
    }
    fn seed(&mut self) -> Result<[u8; 32], RuntimeError> {
        let mut s = [0u8; 32];
        s.copy_from_slice(self.take(32)?);
        Ok(s)
    }
    fn corrupt(&self, what: String) -> RuntimeError {
        RuntimeError::Corrupt {
            kind: self.kind,
            offset: self.offset,
            what,
        }
    }
    /// A polynomial with exactly `q_len` q limbs and `p_len` p limbs, every residue below its prime.
    fn poly(
        &mut self,
        params: &Parameters,
        q_len: usize,
        p_len: usize,
    ) -> Result<RnsPoly, RuntimeError> {
        self.poly_in(params.ring(), q_len, p_len)
    }
    /// As `poly`, with residues checked against the primes of `ring` (e.g. the encapsulation ring).
    fn poly_in(
        &mut self,
        ring: &RingContext,
        q_len: usize,
        p_len: usize,
    ) -> Result<RnsPoly, RuntimeError> {
        self.poly_prefix(ring, q_len, p_len, q_len)
    }
    /// As `poly_in` for a polynomial stored with `q_len` q limbs, keeping only the first `keep_q` of
    /// them (and every P limb): the limbs are parsed and checked in parallel, the others skipped (the
    /// file's checksum covers them).
    fn poly_prefix(
        &mut self,
        ring: &RingContext,
        q_len: usize,
        p_len: usize,
        keep_q: usize,
    ) -> Result<RnsPoly, RuntimeError> {
        let (ql, pl) = (self.u32()? as usize, self.u32()? as usize);
        if ql != q_len || pl != p_len {
            return Err(self.corrupt(format!(
                "polynomial has {ql}+{pl} limbs, expected {q_len}+{p_len}"
            )));
        }
        let form = match self.u8()? {
            0 => Form::Coeff,
            1 => Form::Ntt,
            f => return Err(self.corrupt(format!("unknown polynomial form {f}"))),
        };
        let n = ring.n();
        let start = self.offset;
        let raw = self.take(n * (q_len + p_len) * 8)?;
        let keep_q = keep_q.min(q_len);
        // Every limb is written below (or the polynomial is dropped with the error).
        let mut poly = RnsPoly::pooled_uninit(n, keep_q, p_len, form);
        use rayon::prelude::*;
        let bad = poly
            .data_mut()
            .par_chunks_mut(n)
            .enumerate()
            .filter_map(|(i, out)| {
                // Limb i of the kept polynomial is stored limb `limb` (the P limbs follow all q ones).
                let limb = if i < keep_q { i } else { q_len + i - keep_q };
                let q = ring.modulus(q_len, limb).value();
                let chunk = &raw[limb * n * 8..(limb + 1) * n * 8];
                for (k, (x, w)) in out.iter_mut().zip(chunk.chunks_exact(8)).enumerate() {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(w);
                    *x = u64::from_le_bytes(b);
                    if *x >= q {
                        return Some((limb, k, *x, q));
                    }
                }
                None
            })
            .min();
        if let Some((limb, k, x, q)) = bad {
            self.offset = start + (limb * n + k) * 8;
            return Err(self.corrupt(format!(
                "residue {x} is not below its prime {q} (limb {limb})"
            )));
        }
        Ok(poly)
    }
    /// Skips a polynomial of `q_len` + `p_len` limbs (header checked, residues not: the caller drops
    /// it, and the file's checksum covers it).
    fn skip_poly(&mut self, n: usize, q_len: usize, p_len: usize) -> Result<(), RuntimeError> {
        let (ql, pl) = (self.u32()? as usize, self.u32()? as usize);
        if ql != q_len || pl != p_len {
            return Err(self.corrupt(format!(
                "polynomial has {ql}+{pl} limbs, expected {q_len}+{p_len}"
            )));
        }
        self.u8()?;
        self.take(n * (q_len + p_len) * 8)?;
        Ok(())
    }
    fn end(&self) -> Result<(), RuntimeError> {
        if self.offset != self.bytes.len() {
            return Err(self.corrupt(format!(
                "{} unexpected trailing bytes",
                self.bytes.len() - self.offset
            )));
        }
        Ok(())
    }
}

impl Ciphertext {
    pub fn to_bytes(&self) -> Vec<u8> {
        let size = self.polys.iter().map(|p| p.data().len() * 8).sum();
        let mut w = Writer::new(Kind::Ciphertext, self.fingerprint, size);
        w.u32(self.level as u32);
        w.u64(self.scale.to_bits());
        w.u32(self.slots as u32);
        w.u8(self.polys.len() as u8);
        self.polys.iter().for_each(|p| w.poly(p));
        w.finish()
    }

    pub fn from_bytes(params: &Parameters, bytes: &[u8]) -> Result<Self, RuntimeError> {
        let mut r = Reader::open(bytes, Kind::Ciphertext, params)?;
        let level = r.u32()? as usize;
        if level > params.max_level() {
            return Err(r.corrupt(format!(
                "level {level} exceeds the parameters' {}",
                params.max_level()
            )));
        }
        let scale = f64::from_bits(r.u64()?);
        if !scale.is_finite() || scale < 1.0 {
            return Err(r.corrupt(format!("scale {scale} is not usable")));
        }
        let slots = r.u32()? as usize;
        if !slots.is_power_of_two() || slots > params.max_slots() {
            return Err(r.corrupt(format!("slot count {slots} is not a power of two <= N/2")));
        }
        let count = r.u8()? as usize;
        if !(2..=3).contains(&count) {
            return Err(r.corrupt(format!("{count} polynomials (expected 2 or 3)")));
        }
        let polys = (0..count)
            .map(|_| r.poly(params, level + 1, 0))
            .collect::<Result<Vec<_>, _>>()?;
        if polys.iter().any(|p| p.form() != Form::Ntt) {
            return Err(r.corrupt("ciphertext polynomials must be in NTT form".into()));
        }
        r.end()?;
        Ok(Ciphertext {
            polys,
            level,
            scale,
            slots,
            fingerprint: params.fingerprint(),
        })
    }
}

impl PublicKey {
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::new(
            Kind::PublicKey,
            self.fingerprint,
            self.b.data().len() * 8 + 32,
        );
        w.bytes(&self.seed);
        w.poly(&self.b);
        w.finish()
    }

    pub fn from_bytes(params: &Parameters, bytes: &[u8]) -> Result<Self, RuntimeError> {
        let mut r = Reader::open(bytes, Kind::PublicKey, params)?;
        let seed = r.seed()?;
        let q_len = params.max_level() + 1;
        let b = r.poly(params, q_len, 0)?;
        r.end()?;
        let a = uniform_poly_from_seed(params.ring(), &seed, 0, q_len, 0);
        Ok(PublicKey {
            fingerprint: params.fingerprint(),
            seed,
            b,
            a,
        })
    }
}

/// `seed | max level u32 | digits u32 | b_0 .. b_{digits-1}` (each b over q_0..q_max_level and P).
fn write_switching_key(w: &mut Writer, key: &SwitchingKey) {
    w.bytes(&key.seed);
    w.u32(key.max_level() as u32);
    w.u32(key.b.len() as u32);
    key.b.iter().for_each(|b| w.poly(b));
}

fn read_switching_key(
    r: &mut Reader<'_>,
    params: &Parameters,
) -> Result<SwitchingKey, RuntimeError> {
    read_switching_key_up_to(r, params, None)
}

/// A switching key, cut to ciphertext levels <= `cut` when it is stored for higher ones: only the
/// first `digits_at(cut)` digits and their q limbs 0..=cut (with every P limb) are parsed and expanded
/// (`ckks::sampling`: a limb's stream is named by its place in the chain, so the cut key's uniform
/// half is the stored key's, limb for limb). The same key as reading it whole and cutting it after
/// (`exec::files::truncate_key`), for less work.
fn read_switching_key_up_to(
    r: &mut Reader<'_>,
    params: &Parameters,
    cut: Option<usize>,
) -> Result<SwitchingKey, RuntimeError> {
    let seed = r.seed()?;
    let level = r.u32()? as usize;
    if level > params.max_level() {
        return Err(r.corrupt(format!(
            "switching key made for level {level}, above the parameters' top level {}",
            params.max_level()
        )));
    }
    let digits = r.u32()? as usize;
    if digits != params.digits_at(level) {
        return Err(r.corrupt(format!(
            "switching key up to level {level} has {digits} digits, the parameters use {} there",
            params.digits_at(level)
        )));
    }
    let (q_len, p_len) = (level + 1, params.p().len());
    let kept_level = cut.map_or(level, |c| c.min(level));
    let kept_digits = params.digits_at(kept_level).min(digits);
    let mut b = Vec::with_capacity(kept_digits);
    for d in 0..digits {
        if d < kept_digits {
            b.push(r.poly_prefix(params.ring(), q_len, p_len, kept_level + 1)?);
        } else {
            r.skip_poly(params.n(), q_len, p_len)?;
        }
    }
    let a = crate::ckks::sampling::uniform_polys_from_seed(
        params.ring(),
        &seed,
        kept_digits,
        kept_level + 1,
        p_len,
    );
    Ok(SwitchingKey { seed, b, a })
}

impl EvaluationKeys {
    pub fn to_bytes(&self) -> Vec<u8> {
        let key_size = |k: &SwitchingKey| k.b.iter().map(|p| p.data().len() * 8).sum::<usize>();
        let size = self
            .relin
            .iter()
            .chain(self.galois.values())
            .map(key_size)
            .sum();
        let mut w = Writer::new(Kind::EvaluationKeys, self.fingerprint, size);
        match &self.relin {
            Some(k) => {
                w.u8(1);
                write_switching_key(&mut w, k);
            }
            None => w.u8(0),
        }
        w.u32(self.galois.len() as u32);
        for (&g, k) in &self.galois {
            w.u64(g);
            write_switching_key(&mut w, k);
        }
        w.finish()
    }

    pub fn from_bytes(params: &Parameters, bytes: &[u8]) -> Result<Self, RuntimeError> {
        Self::from_bytes_up_to(params, bytes, None)
    }

    /// As `from_bytes`, with every key cut to ciphertext levels <= `cut` (`None`: as stored) as it is
    /// read: the limbs and digits beyond are neither parsed nor expanded.
    pub fn from_bytes_up_to(
        params: &Parameters,
        bytes: &[u8],
        cut: Option<usize>,
    ) -> Result<Self, RuntimeError> {
        let r = Reader::open_unchecked(bytes, Kind::EvaluationKeys, params)?;
        // The checksum (serial: one multiply per 8 bytes, a third of a key load) runs beside the parse
        // and the expansion of the seeded halves, which are parallel over digits and limbs; nothing
        // parsed is returned unless it holds, and its error comes first, as when it ran before.
        let (checksum_error, parsed) = rayon::join(
            || Reader::checksum_error(bytes, Kind::EvaluationKeys),
            || Self::parse_up_to(r, params, cut),
        );
        match checksum_error {
            Some(e) => Err(e),
            None => parsed,
        }
    }

    /// The body of `from_bytes_up_to` after the header.
    fn parse_up_to(
        mut r: Reader<'_>,
        params: &Parameters,
        cut: Option<usize>,
    ) -> Result<Self, RuntimeError> {
        let relin = match r.u8()? {
            0 => None,
            1 => Some(read_switching_key_up_to(&mut r, params, cut)?),
            f => return Err(r.corrupt(format!("relinearisation flag {f} is neither 0 nor 1"))),
        };
        let count = r.u32()? as usize;
        let two_n = 2 * params.n() as u64;
        let mut galois = BTreeMap::new();
        for _ in 0..count {
            let g = r.u64()?;
            if g % 2 == 0 || g >= two_n {
                return Err(r.corrupt(format!("Galois element {g} is not odd and below 2N")));
            }
            galois.insert(g, read_switching_key_up_to(&mut r, params, cut)?);
        }
        r.end()?;
        Ok(EvaluationKeys {
            fingerprint: params.fingerprint(),
            relin,
            galois,
        })
    }
}

/// The two bootstrapping encapsulation keys (public evaluation material: no secret is written): the
/// switch to the sparse secret as `prime u64 | b | a` over (q_0, p') (a is stored whole: two limbs only),
/// then the switch back as a switching key with a seeded uniform half.
pub(crate) fn encapsulation_keys_to_bytes(
    params: &Parameters,
    to_sparse: &SparseSwitchKey,
    from_sparse: &SwitchingKey,
) -> Vec<u8> {
    let size = (to_sparse.b.data().len() + to_sparse.a.data().len()) * 8
        + from_sparse
            .b
            .iter()
            .map(|p| p.data().len() * 8)
            .sum::<usize>();
    let mut w = Writer::new(Kind::EncapsulationKeys, params.fingerprint(), size);
    w.u64(to_sparse.prime);
    w.poly(&to_sparse.b);
    w.poly(&to_sparse.a);
    write_switching_key(&mut w, from_sparse);
    w.finish()
}

pub(crate) fn encapsulation_keys_from_bytes(
    params: &Parameters,
    bytes: &[u8],
) -> Result<(SparseSwitchKey, SwitchingKey), RuntimeError> {
    let mut r = Reader::open(bytes, Kind::EncapsulationKeys, params)?;
    let prime = r.u64()?;
    if params.q().iter().chain(params.p()).any(|&q| q == prime) {
        return Err(r.corrupt(format!(
            "the ephemeral prime {prime} is already in the modulus chain"
        )));
    }
    // Refuses a prime that is not NTT-friendly for N (the ring cannot be built).
    let ring = encapsulation_ring(params, prime)
        .map_err(|e| r.corrupt(format!("the ephemeral prime {prime} is unusable: {e}")))?;
    let b = r.poly_in(&ring, 2, 0)?;
    let a = r.poly_in(&ring, 2, 0)?;
    if b.form() != Form::Ntt || a.form() != Form::Ntt {
        return Err(r.corrupt("encapsulation key polynomials must be in NTT form".into()));
    }
    let from_sparse = read_switching_key(&mut r, params)?;
    r.end()?;
    Ok((SparseSwitchKey { prime, b, a }, from_sparse))
}

impl SecretKey {
    /// The secret key file (client only): the coefficients in {-1, 0, 1} as bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::new(
            Kind::SecretKey,
            self.params.fingerprint(),
            self.coeffs.len(),
        );
        w.u32(self.coeffs.len() as u32);
        for &c in &self.coeffs {
            w.u8(c as i8 as u8);
        }
        w.finish()
    }

    pub fn from_bytes(params: &Parameters, bytes: &[u8]) -> Result<Self, RuntimeError> {
        let mut r = Reader::open(bytes, Kind::SecretKey, params)?;
        let n = r.u32()? as usize;
        if n != params.n() {
            return Err(r.corrupt(format!(
                "secret key has {n} coefficients, N = {}",
                params.n()
            )));
        }
        let raw = r.take(n)?;
        let mut coeffs = Vec::with_capacity(n);
        for &b in raw {
            let c = b as i8 as i64;
            if !(-1..=1).contains(&c) {
                return Err(r.corrupt(format!("secret coefficient {c} is not in {{-1, 0, 1}}")));
            }
            coeffs.push(c);
        }
        r.end()?;
        Ok(SecretKey::from_coeffs(params, coeffs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ckks::{Decryptor, Encoder, Encryptor, Evaluator, KeyGenerator};
    use fhec_ir::ckks_params::AllowInsecure;

    /// Evaluation keys check their checksum beside the parse (`from_bytes_up_to`): a flipped bit in a
    /// kept limb, in the limbs and digits a cut load skips, in the seed, and in the checksum itself each
    /// give the checksum's error, cut or not; a flipped bit in the header's fingerprint still gives the
    /// header's error first; the untouched bytes parse to the same key either way.
    #[test]
    fn evaluation_keys_refuse_any_flipped_bit_cut_or_not() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys(&[1, 2], false);
        let bytes = keys.to_bytes();
        let whole = EvaluationKeys::from_bytes(&params, &bytes).unwrap();
        let cut = EvaluationKeys::from_bytes_up_to(&params, &bytes, Some(1)).unwrap();
        assert_eq!(whole.galois.len(), 2);
        for (g, k) in &cut.galois {
            assert_eq!(k.max_level(), 1);
            assert_eq!(k.a[0].limb(0), whole.galois[g].a[0].limb(0));
        }
        // After the header (19 bytes): the relinearisation flag and seed, then the first polynomial's
        // limbs; the middle of the file (a later digit, skipped by the cut to level 1); the last
        // residue before the checksum; the checksum.
        let n = bytes.len();
        for at in [20, 40, 200, n / 2, n - 12, n - 1] {
            let mut t = bytes.clone();
            t[at] ^= 0x10;
            for level in [None, Some(1)] {
                let err = EvaluationKeys::from_bytes_up_to(&params, &t, level).unwrap_err();
                assert!(
                    matches!(&err, RuntimeError::Corrupt { what, .. } if what.contains("checksum")),
                    "byte {at}, cut {level:?}: {err:?}"
                );
            }
        }
        let mut t = bytes.clone();
        t[12] ^= 1;
        assert!(matches!(
            EvaluationKeys::from_bytes_up_to(&params, &t, Some(1)),
            Err(RuntimeError::ParamsMismatch { .. })
        ));
    }

    fn setup() -> (Parameters, KeyGenerator) {
        let params =
            Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
        let kg = KeyGenerator::new(&params).unwrap();
        (params, kg)
    }

    #[test]
    fn round_trips_and_still_work() {
        let (params, mut kg) = setup();
        let pk = PublicKey::from_bytes(&params, &kg.public_key().to_bytes()).unwrap();
        let keys = kg.evaluation_keys(&[1], true);
        let keys2 = EvaluationKeys::from_bytes(&params, &keys.to_bytes()).unwrap();
        assert_eq!(keys, keys2);
        let sk_bytes = kg.secret_key().to_bytes();
        let sk = SecretKey::from_bytes(&params, &sk_bytes).unwrap();
        assert_eq!(sk.coeffs, kg.secret_key().coeffs);
        let enc = Encoder::new(&params);
        let v = [0.5, -0.25, 0.125];
        let pt = enc
            .encode_real(
                &v,
                params.slots(),
                params.max_level(),
                params.default_scale(),
            )
            .unwrap();
        let ct = Encryptor::new(&params, pk).unwrap().encrypt(&pt).unwrap();
        let ct2 = Ciphertext::from_bytes(&params, &ct.to_bytes()).unwrap();
        assert_eq!(ct, ct2);
        // The loaded keys evaluate and the loaded secret key decrypts: rotation by 1 of [0.5, -0.25, 0.125, 0...].
        let eval = Evaluator::new(&params, keys2).unwrap();
        let r = eval.rotate(&ct2, 1).unwrap();
        let out = enc
            .decode_real(&Decryptor::new(sk).unwrap().decrypt(&r).unwrap())
            .unwrap();
        // Fresh noise ~2^-26 at N = 2^10 plus one key switch: 1e-5 is generous.
        assert!(
            (out[0] + 0.25).abs() < 1e-5 && (out[1] - 0.125).abs() < 1e-5 && out[2].abs() < 1e-5,
            "{:?}",
            &out[..3]
        );
        // Seeded uniform halves: the public key file is about half of (b, a).
        let pk_len = kg.public_key().to_bytes().len();
        assert!(pk_len < params.n() * (params.max_level() + 1) * 8 + 200);
    }

    #[test]
    fn foreign_garbage_truncated_and_tampered_inputs_are_refused() {
        let (params, mut kg) = setup();
        let other =
            Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap();
        let enc = Encoder::new(&params);
        let pt = enc
            .encode_real(&[1.0], params.slots(), 1, params.default_scale())
            .unwrap();
        let ct = Encryptor::new(&params, kg.public_key())
            .unwrap()
            .encrypt(&pt)
            .unwrap();
        let bytes = ct.to_bytes();
        assert!(matches!(
            Ciphertext::from_bytes(&other, &bytes),
            Err(RuntimeError::ParamsMismatch { .. })
        ));
        assert!(matches!(
            Ciphertext::from_bytes(&params, b"hello world, not a ciphertext"),
            Err(RuntimeError::BadMagic { .. })
        ));
        assert!(matches!(
            Ciphertext::from_bytes(&params, &bytes[..5]),
            Err(RuntimeError::BadMagic { .. })
        ));
        assert!(Ciphertext::from_bytes(&params, &bytes[..bytes.len() / 2]).is_err());
        assert!(matches!(
            Ciphertext::from_bytes(&params, &bytes[..12]),
            Err(RuntimeError::Truncated { .. })
        ));
        let mut tampered = bytes.clone();
        tampered[100] ^= 1;
        assert!(matches!(
            Ciphertext::from_bytes(&params, &tampered),
            Err(RuntimeError::Corrupt { .. })
        ));
        let mut version = bytes.clone();
        version[8] = 9;
        assert!(matches!(
            Ciphertext::from_bytes(&params, &version),
            Err(RuntimeError::UnsupportedVersion { .. })
        ));
        // A public key is not a ciphertext.
        let pk_bytes = kg.public_key().to_bytes();
        assert!(matches!(
            Ciphertext::from_bytes(&params, &pk_bytes),
            Err(RuntimeError::WrongKind { .. })
        ));
        assert!(matches!(
            EvaluationKeys::from_bytes(&other, &kg.evaluation_keys(&[], false).to_bytes()),
            Err(RuntimeError::ParamsMismatch { .. })
        ));
        assert!(matches!(
            SecretKey::from_bytes(&params, &pk_bytes),
            Err(RuntimeError::WrongKind { .. })
        ));
        // Empty input.
        assert!(matches!(
            PublicKey::from_bytes(&params, &[]),
            Err(RuntimeError::BadMagic { .. })
        ));
    }

    /// Rewrites the version field and the checksum, as an older writer would have left them.
    fn with_version(bytes: &[u8], version: u16) -> Vec<u8> {
        let mut out = bytes[..bytes.len() - 8].to_vec();
        out[8..10].copy_from_slice(&version.to_le_bytes());
        let sum = checksum(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Keys of versions 1 and 2 (seeded halves from ChaCha20 per polynomial) are refused with a
    /// message naming the version, the reason and the fix; seedless kinds still load.
    #[test]
    fn old_keys_ask_for_regeneration_and_other_kinds_still_load() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys(&[1], false).to_bytes();
        let pk = kg.public_key().to_bytes();
        for version in [1u16, 2] {
            let err =
                EvaluationKeys::from_bytes(&params, &with_version(&keys, version)).unwrap_err();
            assert!(
                matches!(&err, RuntimeError::Corrupt { what, .. }
                    if what.contains(&format!("format version {version} "))
                        && what.contains("ChaCha20")
                        && what.contains("regenerate the keys (`fhec keygen`)")),
                "{err}"
            );
            let err = PublicKey::from_bytes(&params, &with_version(&pk, version)).unwrap_err();
            assert!(
                matches!(&err, RuntimeError::Corrupt { what, .. } if what.contains("regenerate")),
                "{err}"
            );
        }
        // Version 1 ciphertexts and secret keys have today's layout and no seed.
        let sk = kg.secret_key().to_bytes();
        assert!(SecretKey::from_bytes(&params, &with_version(&sk, 1)).is_ok());
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &with_version(&keys, 0)),
            Err(RuntimeError::UnsupportedVersion { .. })
        ));
    }

    #[test]
    fn truncated_keys_round_trip_and_bad_levels_are_refused() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys_up_to(&[1, 2], true, 1);
        let bytes = keys.to_bytes();
        let back = EvaluationKeys::from_bytes(&params, &bytes).unwrap();
        assert_eq!(back, keys);
        assert!(back.galois.values().all(|k| k.max_level() == 1));
        // Much smaller than the full keys' file: (2 q + 2 p limbs) x 1 digit against (5 + 2) x 3.
        assert!(bytes.len() < kg.evaluation_keys(&[1, 2], true).to_bytes().len() / 2);
        // Cut as they are read: the same keys as read whole and cut after, for every level.
        let full = kg.evaluation_keys(&[1, 2], true);
        let full_bytes = full.to_bytes();
        for level in 0..=params.max_level() + 1 {
            let cut = EvaluationKeys::from_bytes_up_to(&params, &full_bytes, Some(level)).unwrap();
            let want =
                |k: &SwitchingKey| crate::exec::files::truncate_key(&params, k.clone(), level);
            assert_eq!(cut.relin, full.relin.as_ref().map(want), "level {level}");
            for (g, k) in &full.galois {
                assert_eq!(cut.galois[g], want(k), "level {level}, element {g}");
            }
        }
        // A level above the chain, or a digit count that does not match the level, is corrupt.
        let mut w = Writer::new(Kind::EvaluationKeys, params.fingerprint(), 0);
        w.u8(1);
        w.bytes(&[0u8; 32]);
        w.u32(params.max_level() as u32 + 1);
        w.u32(1);
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &w.finish()),
            Err(RuntimeError::Corrupt { .. })
        ));
        let mut w = Writer::new(Kind::EvaluationKeys, params.fingerprint(), 0);
        w.u8(1);
        w.bytes(&[0u8; 32]);
        w.u32(1);
        w.u32(params.dnum() as u32);
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &w.finish()),
            Err(RuntimeError::Corrupt { .. })
        ));
    }
}
