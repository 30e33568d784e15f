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
/// Version 4: evaluation keys carry a checksum per limb in a table before the residues (see
/// `EvaluationKeys::to_bytes`), so that a load cut to a level reads and checks only the limbs it keeps;
/// version 3 evaluation keys (one checksum over the whole file) still load. The other kinds are laid
/// out as in version 3.
pub const FORMAT_VERSION: u16 = 4;

/// The first version whose evaluation keys have the per-limb layout.
const EVAL_KEYS_PER_LIMB_VERSION: u16 = 4;
/// Header: magic, version, kind, fingerprint.
const HEADER_LEN: usize = 8 + 2 + 1 + 8;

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

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// The version-4 checksum of one limb's residues: word-wise FNV-1a in four interleaved lanes (word i
/// feeds lane i mod 4), the four lane hashes then folded by FNV-1a. Why four lanes: one FNV-1a chain is
/// latency-bound (a dependent multiply per word, ~85 us per 2^16-word limb); four independent chains
/// run at the multiplier's throughput. The strength is FNV-1a's: each step h -> (h ^ w) P is a bijection
/// of h for a fixed word and of w for a fixed h, so changing any one word of a limb always changes its
/// lane's hash and hence the folded one; other damage passes with probability ~2^-64. Like version 3's
/// checksum it guards against corruption and truncation of a file the server holds, not against
/// someone able to rewrite the file (who could recompute any unkeyed checksum): the same threat.
pub(crate) fn limb_checksum(words: &[u64]) -> u64 {
    let mut lanes = [FNV_OFFSET; 4];
    let mut quads = words.chunks_exact(4);
    for q in &mut quads {
        for (h, &w) in lanes.iter_mut().zip(q) {
            *h = (*h ^ w).wrapping_mul(FNV_PRIME);
        }
    }
    for (h, &w) in lanes.iter_mut().zip(quads.remainder()) {
        *h = (*h ^ w).wrapping_mul(FNV_PRIME);
    }
    fold_lanes(lanes)
}

fn fold_lanes(lanes: [u64; 4]) -> u64 {
    lanes
        .iter()
        .fold(FNV_OFFSET, |h, &l| (h ^ l).wrapping_mul(FNV_PRIME))
}

/// Decodes one stored limb (`raw`: little-endian words) into `out` in one pass: returns the limb's
/// `limb_checksum` and the index of the first residue not below `q`, if any (found in a second pass:
/// the first pass only or-s the comparisons, so that it stays branch-free).
fn decode_limb(raw: &[u8], q: u64, out: &mut [u64]) -> (u64, Option<usize>) {
    let mut lanes = [FNV_OFFSET; 4];
    let mut high = false;
    let mut words = raw.chunks_exact(32).zip(out.chunks_exact_mut(4));
    for (bytes, outs) in &mut words {
        for (j, (h, o)) in lanes.iter_mut().zip(outs.iter_mut()).enumerate() {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[8 * j..8 * j + 8]);
            let x = u64::from_le_bytes(b);
            *h = (*h ^ x).wrapping_mul(FNV_PRIME);
            high |= x >= q;
            *o = x;
        }
    }
    // A limb of fewer than 4 words or not a multiple of 4 (only in tests of tiny rings).
    let done = out.len() / 4 * 4;
    for (i, o) in out[done..].iter_mut().enumerate() {
        let mut b = [0u8; 8];
        b.copy_from_slice(&raw[8 * (done + i)..8 * (done + i) + 8]);
        let x = u64::from_le_bytes(b);
        lanes[i] = (lanes[i] ^ x).wrapping_mul(FNV_PRIME);
        high |= x >= q;
        *o = x;
    }
    let bad = if high {
        out.iter().position(|&x| x >= q)
    } else {
        None
    };
    (fold_lanes(lanes), bad)
}

struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    fn new(kind: Kind, fingerprint: u64, capacity: usize) -> Self {
        Self::with_version(kind, fingerprint, capacity, FORMAT_VERSION)
    }
    /// A writer of another version's header (the layout that follows is the caller's).
    fn with_version(kind: Kind, fingerprint: u64, capacity: usize, version: u16) -> Self {
        let mut buf = Vec::with_capacity(capacity + 32);
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&version.to_le_bytes());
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
    fn poly_header(&mut self, p: &RnsPoly) {
        self.u32(p.q_len() as u32);
        self.u32(p.p_len() as u32);
        self.u8(match p.form() {
            Form::Coeff => 0,
            Form::Ntt => 1,
        });
    }
    fn poly(&mut self, p: &RnsPoly) {
        self.poly_header(p);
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
    /// The version-4 file:
    /// ```text
    /// header | table length u64 | table | table checksum u64 | residues
    /// table:    relinearisation flag u8 [| key] | count u32 | per Galois key: element u64 | key
    /// key:      seed [u8; 32] | max level u32 | digits u32 | per digit b_d:
    ///           q_len u32 | p_len u32 | form u8 | one checksum u64 per limb (q limbs, then P)
    /// residues: the limbs of every b_d in the table's order, N little-endian u64 each
    /// ```
    /// The table checksum is version 3's word-wise FNV-1a over everything before it; each limb has its
    /// own (`limb_checksum`). So a load cut to a level (`read_up_to`) reads the table and then only the
    /// limbs it keeps, each straight into the key's buffer and checked there, in parallel; version 3
    /// had one checksum over the whole file, which a load had to read and hash whole, serially.
    pub fn to_bytes(&self) -> Vec<u8> {
        use rayon::prelude::*;
        let keys = || self.relin.iter().chain(self.galois.values());
        let residues: usize = keys()
            .map(|k| k.b.iter().map(|p| p.data().len() * 8).sum::<usize>())
            .sum();
        let mut table = Writer { buf: Vec::new() };
        let key_table = |t: &mut Writer, k: &SwitchingKey| {
            t.bytes(&k.seed);
            t.u32(k.max_level() as u32);
            t.u32(k.b.len() as u32);
            for b in &k.b {
                t.poly_header(b);
                let sums: Vec<u64> = b.data().par_chunks(b.n()).map(limb_checksum).collect();
                sums.iter().for_each(|&s| t.u64(s));
            }
        };
        match &self.relin {
            Some(k) => {
                table.u8(1);
                key_table(&mut table, k);
            }
            None => table.u8(0),
        }
        table.u32(self.galois.len() as u32);
        for (&g, k) in &self.galois {
            table.u64(g);
            key_table(&mut table, k);
        }
        let mut w = Writer::new(
            Kind::EvaluationKeys,
            self.fingerprint,
            table.buf.len() + 16 + residues,
        );
        w.u64(table.buf.len() as u64);
        w.bytes(&table.buf);
        let sum = checksum(&w.buf);
        w.u64(sum);
        for b in keys().flat_map(|k| &k.b) {
            for &x in b.data() {
                w.buf.extend_from_slice(&x.to_le_bytes());
            }
        }
        w.buf
    }

    /// The version-3 file (one checksum over everything), as older fhec wrote it: kept so that the
    /// tests can show such files still load.
    #[cfg(test)]
    pub(crate) fn to_bytes_v3(&self) -> Vec<u8> {
        let key_size = |k: &SwitchingKey| k.b.iter().map(|p| p.data().len() * 8).sum::<usize>();
        let size = self
            .relin
            .iter()
            .chain(self.galois.values())
            .map(key_size)
            .sum();
        let mut w = Writer::with_version(Kind::EvaluationKeys, self.fingerprint, size, 3);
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
        if version_of(bytes).is_some_and(|v| v >= EVAL_KEYS_PER_LIMB_VERSION) {
            let head = &bytes[..bytes.len().min(HEADER_LEN + 8)];
            return read_eval_keys_v4(params, bytes, head, cut).map_err(|e| match e {
                KeyReadError::Format(e) => e,
                // A slice fails a read only past its end, which the size checks before rule out.
                KeyReadError::Io(e) => RuntimeError::Corrupt {
                    kind: Kind::EvaluationKeys.name(),
                    offset: bytes.len(),
                    what: format!("cannot read: {e}"),
                },
            });
        }
        Self::from_bytes_v3_up_to(params, bytes, cut)
    }

    /// As `from_bytes_up_to`, from `src` (one item of a key file on disk, say): a version-4 file is
    /// read table first and then limb by limb, only the limbs kept, each into the key's own buffer
    /// (no copy of the whole file, none of the limbs a cut skips); an older one is read whole and
    /// parsed as before.
    pub fn read_up_to(
        params: &Parameters,
        src: &(impl ReadAt + ?Sized),
        cut: Option<usize>,
    ) -> Result<Self, KeyReadError> {
        let size = src.size();
        let mut head = vec![0u8; size.min((HEADER_LEN + 8) as u64) as usize];
        src.read_exact_at(&mut head, 0).map_err(KeyReadError::Io)?;
        if version_of(&head).is_some_and(|v| v >= EVAL_KEYS_PER_LIMB_VERSION) {
            return read_eval_keys_v4(params, src, &head, cut);
        }
        let len = usize::try_from(size)
            .map_err(|_| KeyReadError::Io(std::io::ErrorKind::InvalidData.into()))?;
        let mut bytes = vec![0u8; len];
        src.read_exact_at(&mut bytes, 0).map_err(KeyReadError::Io)?;
        Ok(Self::from_bytes_v3_up_to(params, &bytes, cut)?)
    }

    /// `from_bytes_up_to` of a file of version 3 or older (whose header says so).
    fn from_bytes_v3_up_to(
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

/// The version of a file whose magic is ours (None: too short, or not an fhec CKKS file).
fn version_of(bytes: &[u8]) -> Option<u16> {
    (bytes.len() >= MAGIC.len() + 2 && &bytes[..MAGIC.len()] == MAGIC)
        .then(|| u16::from_le_bytes([bytes[8], bytes[9]]))
}

/// Where `EvaluationKeys::read_up_to` reads from: a slice, or (`exec::files`) one item of a key file.
pub trait ReadAt: Sync {
    /// The length in bytes.
    fn size(&self) -> u64;
    /// Fills `buf` from `offset` on (an error if the source ends first).
    fn read_exact_at(&self, buf: &mut [u8], offset: u64) -> std::io::Result<()>;
}

impl ReadAt for [u8] {
    fn size(&self) -> u64 {
        self.len() as u64
    }
    fn read_exact_at(&self, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
        let from = usize::try_from(offset)
            .ok()
            .and_then(|s| self.get(s..s.checked_add(buf.len())?));
        match from {
            Some(from) => {
                buf.copy_from_slice(from);
                Ok(())
            }
            None => Err(std::io::ErrorKind::UnexpectedEof.into()),
        }
    }
}

/// Why `EvaluationKeys::read_up_to` failed.
#[derive(Debug)]
pub enum KeyReadError {
    /// The source could not be read (the caller knows its name).
    Io(std::io::Error),
    /// It was read and is not a valid evaluation-keys file.
    Format(RuntimeError),
}

impl From<RuntimeError> for KeyReadError {
    fn from(e: RuntimeError) -> Self {
        KeyReadError::Format(e)
    }
}

/// One switching key's entry in a version-4 table.
struct KeyTable {
    /// None: the relinearisation key; else the Galois element.
    element: Option<u64>,
    seed: [u8; 32],
    level: usize,
    /// Per digit: the form and the checksum of every stored limb.
    digits: Vec<(Form, Vec<u64>)>,
}

impl KeyTable {
    fn name(&self) -> String {
        match self.element {
            None => "the relinearisation key".into(),
            Some(g) => format!("the Galois key of element {g}"),
        }
    }
}

/// One switching key's table entry (checked as `read_switching_key_up_to` checks a version-3 key).
fn read_key_table(
    r: &mut Reader<'_>,
    params: &Parameters,
    element: Option<u64>,
) -> Result<KeyTable, RuntimeError> {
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
    let mut table = Vec::with_capacity(digits);
    for _ in 0..digits {
        let (ql, pl) = (r.u32()? as usize, r.u32()? as usize);
        if ql != q_len || pl != p_len {
            return Err(r.corrupt(format!(
                "polynomial has {ql}+{pl} limbs, expected {q_len}+{p_len}"
            )));
        }
        let form = match r.u8()? {
            0 => Form::Coeff,
            1 => Form::Ntt,
            f => return Err(r.corrupt(format!("unknown polynomial form {f}"))),
        };
        let sums = (0..q_len + p_len)
            .map(|_| r.u64())
            .collect::<Result<Vec<_>, _>>()?;
        table.push((form, sums));
    }
    Ok(KeyTable {
        element,
        seed,
        level,
        digits: table,
    })
}

/// One kept limb to read: where it is stored, where it goes, what it must hash to.
struct LimbJob<'a> {
    out: &'a mut [u64],
    offset: u64,
    sum: u64,
    q: u64,
    key: usize,
    digit: usize,
    limb: usize,
}

/// Why a limb was refused (the first in file order is reported).
struct LimbFault {
    offset: u64,
    key: usize,
    digit: usize,
    limb: usize,
    what: LimbFaultKind,
}

enum LimbFaultKind {
    Io(std::io::Error),
    Checksum,
    Residue { index: usize, x: u64, q: u64 },
}

thread_local! {
    /// One limb's bytes as read, reused by the loads on this thread (taken out while in use).
    static LIMB_BYTES: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn read_limb(src: &(impl ReadAt + ?Sized), job: LimbJob<'_>) -> Result<(), LimbFault> {
    let mut raw = LIMB_BYTES.with(|b| std::mem::take(&mut *b.borrow_mut()));
    // Grows (and zeroes) only the first time on a thread: every byte is read over below.
    raw.resize(job.out.len() * 8, 0);
    let what = match src.read_exact_at(&mut raw, job.offset) {
        Err(e) => Some(LimbFaultKind::Io(e)),
        Ok(()) => match decode_limb(&raw, job.q, job.out) {
            (sum, _) if sum != job.sum => Some(LimbFaultKind::Checksum),
            (_, Some(index)) => Some(LimbFaultKind::Residue {
                index,
                x: job.out[index],
                q: job.q,
            }),
            _ => None,
        },
    };
    LIMB_BYTES.with(|b| *b.borrow_mut() = raw);
    match what {
        None => Ok(()),
        Some(what) => Err(LimbFault {
            offset: job.offset,
            key: job.key,
            digit: job.digit,
            limb: job.limb,
            what,
        }),
    }
}

/// A version-4 evaluation-keys file from `src` (`head`: its first bytes, up to the table length),
/// every key cut to ciphertext levels <= `cut`: the table is read and checked, then the kept limbs
/// are read, decoded and checked limb by limb in parallel, beside the expansion of the seeded halves;
/// the limbs and digits a cut drops are not read at all. Nothing is returned unless every kept limb
/// holds; the first fault in file order is the error.
fn read_eval_keys_v4(
    params: &Parameters,
    src: &(impl ReadAt + ?Sized),
    head: &[u8],
    cut: Option<usize>,
) -> Result<EvaluationKeys, KeyReadError> {
    use rayon::prelude::*;
    let kind = Kind::EvaluationKeys;
    let name = kind.name();
    // Magic, version, kind and fingerprint (the table length stands where `open_unchecked` expects a
    // checksum, so a file shorter than a header and the length is refused as truncated).
    Reader::open_unchecked(head, kind, params)?;
    let size = src.size();
    let table_len =
        u64::from_le_bytes(head[HEADER_LEN..HEADER_LEN + 8].try_into().map_err(|_| {
            RuntimeError::Truncated {
                kind: name,
                offset: head.len(),
                needed: 8,
            }
        })?);
    let table_end = ((HEADER_LEN + 8) as u64)
        .checked_add(table_len)
        .and_then(|e| e.checked_add(8))
        .filter(|&e| e <= size)
        .ok_or_else(|| RuntimeError::Corrupt {
            kind: name,
            offset: HEADER_LEN,
            what: format!(
                "a key table of {table_len} bytes does not fit in the file's {size} bytes: the file \
                 is truncated or was modified"
            ),
        })?;
    let mut table = vec![0u8; table_end as usize];
    src.read_exact_at(&mut table, 0).map_err(KeyReadError::Io)?;
    let (body, sum) = table.split_at(table.len() - 8);
    let mut stored = [0u8; 8];
    stored.copy_from_slice(sum);
    if checksum(body) != u64::from_le_bytes(stored) {
        return Err(RuntimeError::Corrupt {
            kind: name,
            offset: body.len(),
            what: "the key table fails its checksum: the file is truncated or was modified".into(),
        }
        .into());
    }
    let mut r = Reader {
        bytes: body,
        offset: HEADER_LEN + 8,
        kind: name,
    };
    let mut keys = Vec::new();
    match r.u8()? {
        0 => {}
        1 => keys.push(read_key_table(&mut r, params, None)?),
        f => {
            return Err(r
                .corrupt(format!("relinearisation flag {f} is neither 0 nor 1"))
                .into())
        }
    }
    let count = r.u32()? as usize;
    let two_n = 2 * params.n() as u64;
    for _ in 0..count {
        let g = r.u64()?;
        if g % 2 == 0 || g >= two_n {
            return Err(r
                .corrupt(format!("Galois element {g} is not odd and below 2N"))
                .into());
        }
        keys.push(read_key_table(&mut r, params, Some(g))?);
    }
    r.end()?;

    let (n, p_len) = (params.n(), params.p().len());
    let limb_bytes = (n * 8) as u64;
    let stored_limbs: u64 = keys
        .iter()
        .map(|k| (k.digits.len() * (k.level + 1 + p_len)) as u64)
        .sum();
    let expected = table_end + stored_limbs * limb_bytes;
    if size < expected {
        return Err(RuntimeError::Truncated {
            kind: name,
            offset: size as usize,
            needed: (expected - size) as usize,
        }
        .into());
    }
    if size > expected {
        return Err(RuntimeError::Corrupt {
            kind: name,
            offset: expected as usize,
            what: format!("{} unexpected trailing bytes", size - expected),
        }
        .into());
    }
    // (kept level, kept digits) per key.
    let kept: Vec<(usize, usize)> = keys
        .iter()
        .map(|k| {
            let level = cut.map_or(k.level, |c| c.min(k.level));
            (level, params.digits_at(level).min(k.digits.len()))
        })
        .collect();
    // Every limb is written by its job below (or the polynomials are dropped with the error).
    let mut b: Vec<Vec<RnsPoly>> = keys
        .iter()
        .zip(&kept)
        .map(|(k, &(level, digits))| {
            k.digits[..digits]
                .iter()
                .map(|&(form, _)| RnsPoly::pooled_uninit(n, level + 1, p_len, form))
                .collect()
        })
        .collect();
    let ring = params.ring();
    let mut jobs = Vec::new();
    let mut at = table_end;
    for (key, (k, polys)) in keys.iter().zip(b.iter_mut()).enumerate() {
        let q_len = k.level + 1;
        let mut polys = polys.iter_mut();
        for (digit, (_, sums)) in k.digits.iter().enumerate() {
            if let Some(poly) = polys.next() {
                let keep_q = poly.q_len();
                for (i, out) in poly.data_mut().chunks_mut(n).enumerate() {
                    // Limb i of the kept polynomial is stored limb `limb` (the P limbs follow all q ones).
                    let limb = if i < keep_q { i } else { q_len + i - keep_q };
                    jobs.push(LimbJob {
                        out,
                        offset: at + limb as u64 * limb_bytes,
                        sum: sums[limb],
                        q: ring.modulus(q_len, limb).value(),
                        key,
                        digit,
                        limb,
                    });
                }
            }
            at += (q_len + p_len) as u64 * limb_bytes;
        }
    }
    let (fault, a) = rayon::join(
        || {
            jobs.into_par_iter()
                .filter_map(|job| read_limb(src, job).err())
                .min_by_key(|f| f.offset)
        },
        || {
            keys.par_iter()
                .zip(&kept)
                .map(|(k, &(level, digits))| {
                    crate::ckks::sampling::uniform_polys_from_seed(
                        ring,
                        &k.seed,
                        digits,
                        level + 1,
                        p_len,
                    )
                })
                .collect::<Vec<_>>()
        },
    );
    if let Some(f) = fault {
        let key = keys[f.key].name();
        let (digit, limb) = (f.digit, f.limb);
        let corrupt = |offset: u64, what: String| {
            KeyReadError::Format(RuntimeError::Corrupt {
                kind: name,
                offset: offset as usize,
                what,
            })
        };
        return Err(match f.what {
            LimbFaultKind::Io(e) => KeyReadError::Io(e),
            LimbFaultKind::Checksum => corrupt(
                f.offset,
                format!(
                    "limb {limb} of digit {digit} of {key} fails its checksum: the file is \
                     truncated or was modified"
                ),
            ),
            LimbFaultKind::Residue { index, x, q } => corrupt(
                f.offset + index as u64 * 8,
                format!(
                    "residue {x} is not below its prime {q} (limb {limb} of digit {digit} of {key})"
                ),
            ),
        });
    }
    let mut out = EvaluationKeys {
        fingerprint: params.fingerprint(),
        relin: None,
        galois: BTreeMap::new(),
    };
    for ((k, b), a) in keys.into_iter().zip(b).zip(a) {
        let key = SwitchingKey { seed: k.seed, b, a };
        match k.element {
            None => out.relin = Some(key),
            Some(g) => {
                out.galois.insert(g, key);
            }
        }
    }
    Ok(out)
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

    /// Version-3 evaluation keys (`to_bytes_v3`) check their checksum beside the parse
    /// (`from_bytes_up_to`): a flipped bit in a kept limb, in the limbs and digits a cut load skips, in the seed, and in the checksum itself each
    /// give the checksum's error, cut or not; a flipped bit in the header's fingerprint still gives the
    /// header's error first; the untouched bytes parse to the same key either way.
    #[test]
    fn evaluation_keys_refuse_any_flipped_bit_cut_or_not() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys(&[1, 2], false);
        let bytes = keys.to_bytes_v3();
        assert_eq!(version_of(&bytes), Some(3));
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
        let mut w = Writer::with_version(Kind::EvaluationKeys, params.fingerprint(), 0, 3);
        w.u8(1);
        w.bytes(&[0u8; 32]);
        w.u32(params.max_level() as u32 + 1);
        w.u32(1);
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &w.finish()),
            Err(RuntimeError::Corrupt { .. })
        ));
        let mut w = Writer::with_version(Kind::EvaluationKeys, params.fingerprint(), 0, 3);
        w.u8(1);
        w.bytes(&[0u8; 32]);
        w.u32(1);
        w.u32(params.dnum() as u32);
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &w.finish()),
            Err(RuntimeError::Corrupt { .. })
        ));
    }

    /// The four-lane checksum, written out the plain way: lane i mod 4 gets word i, then the lanes are
    /// folded in order, FNV-1a throughout.
    fn reference_limb_checksum(words: &[u64]) -> u64 {
        let mut lanes = [0xcbf2_9ce4_8422_2325u64; 4];
        for (i, &w) in words.iter().enumerate() {
            lanes[i % 4] = (lanes[i % 4] ^ w).wrapping_mul(0x0000_0100_0000_01b3);
        }
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for l in lanes {
            h = (h ^ l).wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }

    /// `decode_limb` gives back the words, the writer's `limb_checksum` of them (both equal to the plain
    /// reference, for every length including tails of fewer than 4 words) and the first residue not
    /// below q; and changing any single word changes the checksum (FNV-1a's steps are bijections).
    #[test]
    fn limb_checksums_decode_and_catch_every_single_word_change() {
        let q = 1u64 << 40;
        for len in 0..12usize {
            let words: Vec<u64> = (0..len as u64)
                .map(|i| (i * 0x9e37_79b9_7f4a) % q)
                .collect();
            let raw: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
            let mut out = vec![0u64; len];
            let (sum, bad) = decode_limb(&raw, q, &mut out);
            assert_eq!(out, words, "length {len}");
            assert_eq!(sum, reference_limb_checksum(&words), "length {len}");
            assert_eq!(limb_checksum(&words), sum, "length {len}");
            assert_eq!(bad, None);
            for at in 0..len {
                for flip in [1u64, 1 << 39, 1 << 63] {
                    let mut w = words.clone();
                    w[at] ^= flip;
                    assert_ne!(
                        limb_checksum(&w),
                        sum,
                        "length {len}, word {at}, flip {flip:x}"
                    );
                }
                let mut high = raw.clone();
                high[8 * at..8 * at + 8].copy_from_slice(&q.to_le_bytes());
                let (_, bad) = decode_limb(&high, q, &mut out);
                assert_eq!(bad, Some(at));
            }
        }
    }

    /// Version 4 (what `to_bytes` writes): the same keys as version 3 at every cut, from bytes and
    /// through `read_up_to`; the file is the version-3 one plus 8 bytes a limb and the table's length
    /// (the table's checksum stands for the file's).
    #[test]
    fn version_4_keys_are_the_version_3_keys_at_every_cut() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys(&[1, 3], true);
        let (v4, v3) = (keys.to_bytes(), keys.to_bytes_v3());
        assert_eq!(version_of(&v4), Some(FORMAT_VERSION));
        let limbs: usize = keys
            .relin
            .iter()
            .chain(keys.galois.values())
            .map(|k| k.b.iter().map(|b| b.q_len() + b.p_len()).sum::<usize>())
            .sum();
        assert_eq!(v4.len(), v3.len() + 8 * limbs + 8);
        assert_eq!(EvaluationKeys::from_bytes(&params, &v4).unwrap(), keys);
        for cut in [
            None,
            Some(0),
            Some(1),
            Some(2),
            Some(params.max_level() + 3),
        ] {
            let want = EvaluationKeys::from_bytes_up_to(&params, &v3, cut).unwrap();
            assert_eq!(
                EvaluationKeys::from_bytes_up_to(&params, &v4, cut).unwrap(),
                want
            );
            assert_eq!(
                EvaluationKeys::read_up_to(&params, &v4[..], cut).unwrap(),
                want
            );
            assert_eq!(
                EvaluationKeys::read_up_to(&params, &v3[..], cut).unwrap(),
                want
            );
        }
        // No keys at all.
        let none = EvaluationKeys {
            fingerprint: params.fingerprint(),
            relin: None,
            galois: BTreeMap::new(),
        };
        assert_eq!(
            EvaluationKeys::from_bytes(&params, &none.to_bytes()).unwrap(),
            none
        );
    }

    /// Version 4 refuses damage in what it reads: in a whole load every byte (the header's errors; the
    /// table's checksum; a limb's checksum, naming limb, digit and key); in a cut load the same in the
    /// table and the limbs it keeps, while the limbs it drops are not read (their damage is the key
    /// file's item checksum's to find, at open: `exec::files`). Every truncation is refused. A residue
    /// above its prime under a consistent checksum is named as such.
    #[test]
    fn version_4_keys_refuse_damage_in_what_they_read_and_every_truncation() {
        let (params, mut kg) = setup();
        let keys = kg.evaluation_keys(&[1], false);
        let g = *keys.galois.keys().next().unwrap();
        let keys = EvaluationKeys {
            relin: None,
            ..keys
        };
        let bytes = keys.to_bytes();
        let key = &keys.galois[&g];
        let (n, p_len) = (params.n(), params.p().len());
        let q_len = key.max_level() + 1;
        // Header, table length, flag, count, element, seed, level and digits, per digit the polynomial
        // header and the checksums, the table checksum.
        let table_end =
            HEADER_LEN + 8 + 1 + 4 + 8 + 32 + 8 + key.digits() * (9 + 8 * (q_len + p_len)) + 8;
        assert_eq!(
            bytes.len(),
            table_end + key.digits() * (q_len + p_len) * n * 8
        );
        let limb_at =
            |digit: usize, limb: usize| table_end + (digit * (q_len + p_len) + limb) * n * 8;
        let cut = 1;
        assert_eq!(params.digits_at(cut), 1);
        assert!(key.digits() > 1);
        let flipped = |at: usize| {
            let mut t = bytes.clone();
            t[at] ^= 0x10;
            t
        };
        let is = |e: &RuntimeError, text: &str| matches!(e, RuntimeError::Corrupt { what, .. } if what.contains(text));
        // Header.
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &flipped(12)),
            Err(RuntimeError::ParamsMismatch { .. })
        ));
        assert!(matches!(
            EvaluationKeys::from_bytes(&params, &flipped(0)),
            Err(RuntimeError::BadMagic { .. })
        ));
        // The table length, the table (element, seed, a limb checksum) and the table's checksum.
        for at in [
            HEADER_LEN,
            HEADER_LEN + 9,
            HEADER_LEN + 20,
            table_end - 20,
            table_end - 1,
        ] {
            for level in [None, Some(cut)] {
                let e = EvaluationKeys::from_bytes_up_to(&params, &flipped(at), level).unwrap_err();
                assert!(
                    is(&e, "key table") && is(&e, "truncated or was modified"),
                    "byte {at}, cut {level:?}: {e}"
                );
            }
        }
        // Kept limbs: q limbs 0 and 1 and the first P limb of digit 0, in both loads.
        for (digit, limb) in [(0, 0), (0, 1), (0, q_len)] {
            for level in [None, Some(cut)] {
                let at = limb_at(digit, limb) + 8 * 5 + 3;
                let e = EvaluationKeys::from_bytes_up_to(&params, &flipped(at), level).unwrap_err();
                let text = format!(
                    "limb {limb} of digit {digit} of the Galois key of element {g} fails its checksum"
                );
                assert!(is(&e, &text), "byte {at}, cut {level:?}: {e}");
            }
        }
        // Dropped by the cut: q limb cut + 1 of digit 0 and the last digit; a whole load refuses them.
        let want = EvaluationKeys::from_bytes_up_to(&params, &bytes, Some(cut)).unwrap();
        let last = key.digits() - 1;
        for (digit, limb) in [(0, cut + 1), (last, 0), (last, q_len + p_len - 1)] {
            let at = limb_at(digit, limb) + 17;
            let t = flipped(at);
            assert_eq!(
                EvaluationKeys::from_bytes_up_to(&params, &t, Some(cut)).unwrap(),
                want,
                "byte {at} is not read by the cut"
            );
            let e = EvaluationKeys::from_bytes(&params, &t).unwrap_err();
            assert!(is(&e, &format!("limb {limb} of digit {digit} ")), "{e}");
        }
        // Every truncation (and one byte too many) is an error, never a key.
        let step = (bytes.len() / 97).max(1);
        let lens =
            (0..bytes.len())
                .step_by(step)
                .chain([bytes.len() - 1, table_end, table_end - 1]);
        for len in lens {
            for level in [None, Some(cut)] {
                assert!(
                    EvaluationKeys::from_bytes_up_to(&params, &bytes[..len], level).is_err(),
                    "cut to {len} bytes, level {level:?}"
                );
            }
        }
        let mut long = bytes.clone();
        long.push(0);
        let e = EvaluationKeys::from_bytes(&params, &long).unwrap_err();
        assert!(is(&e, "1 unexpected trailing bytes"), "{e}");
        let e = EvaluationKeys::from_bytes(&params, &bytes[..bytes.len() - 8]).unwrap_err();
        assert!(
            matches!(e, RuntimeError::Truncated { needed: 8, .. }),
            "{e}"
        );
        // A residue at its prime, written with a matching checksum: named as a residue, where it is.
        let mut bad_key = key.clone();
        let q0 = params.q()[0];
        bad_key.b[0].data_mut()[7] = q0;
        let mut bad = keys.clone();
        bad.galois.insert(g, bad_key);
        let e = EvaluationKeys::from_bytes_up_to(&params, &bad.to_bytes(), Some(cut)).unwrap_err();
        let text = format!("residue {q0} is not below its prime {q0} (limb 0 of digit 0 ");
        assert!(
            matches!(&e, RuntimeError::Corrupt { what, offset, .. }
                if what.contains(&text) && *offset == limb_at(0, 0) + 7 * 8),
            "{e}"
        );
        // A table whose key is made for a level above the chain (its checksum right) is corrupt.
        let mut table = Writer { buf: Vec::new() };
        table.u8(1);
        table.bytes(&[0u8; 32]);
        table.u32(params.max_level() as u32 + 1);
        table.u32(1);
        let mut w = Writer::new(Kind::EvaluationKeys, params.fingerprint(), 0);
        w.u64(table.buf.len() as u64);
        w.bytes(&table.buf);
        let sum = checksum(&w.buf);
        w.u64(sum);
        let e = EvaluationKeys::from_bytes(&params, &w.buf).unwrap_err();
        assert!(is(&e, "above the parameters' top level"), "{e}");
    }
}
