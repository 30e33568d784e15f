//! Key and ciphertext files of a plan: CKKS files (each carrying the parameter fingerprint and its own
//! checksum) as the items of a container that carries the plan's fingerprint and the key set's id, so
//! that keys or ciphertexts made for one plan, or under another keygen's keys, are refused.
//!
//! ```text
//! head:    magic "FHECPLAN" | version u16 | kind u8 | key set id [u8; 16] | fingerprint len u16 | fingerprint
//! body:    the items' bytes, back to back
//! index:   groups u32 | per group: items u32 | per item: tag u64, len u64, checksum u64
//! trailer: index offset u64 | checksum u64 (over head, index and index offset)
//! ```
//!
//! The index comes last so that a writer can stream items of unknown size (keygen writes each key as
//! it makes it and drops it); a reader finds every item's offset from the index without reading the
//! body, which is what lets the server load one evaluation key when it first needs it. Item checksums
//! are word-wise FNV-1a; a reader of a whole file checks them all at open, so a corrupt key is an
//! error before the run starts, not mid-run.
//!
//! An evaluation-keys file has one group of switching keys, one item per key (tag 0: relinearisation,
//! tag g: the Galois key of element g, always odd), each a single-key `EvaluationKeys` CKKS file, and
//! for a bootstrapping plan a second group holding the encapsulation keys. Ciphertext files have one
//! group per tensor, tagged by position.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use fhec_ir::plan::{CtOp, Plan};
use rayon::prelude::*;

use crate::ckks::serial::{KeyReadError, ReadAt};
use crate::ckks::{Ciphertext, EvaluationKeys, Parameters, PublicKey, SecretKey, SwitchingKey};
use crate::exec::client::EncapsulationKeys;
use crate::exec::error::ExecError;

const MAGIC: &[u8; 8] = b"FHECPLAN";
/// Bumped on any layout change; readers refuse other versions. Version 2: key set id, trailing item
/// index with per-item checksums, one item per evaluation key.
pub const CONTAINER_VERSION: u16 = 2;
/// The tag of the relinearisation key in an evaluation-keys file (Galois elements are odd).
pub const RELINEARIZATION_TAG: u64 = 0;
/// Bytes read at a time when checking a file's items.
const CHECK_CHUNK: usize = 8 << 20;

/// What a file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum FileKind {
    /// Encrypted inputs (`fhec encrypt`): groups are the plan's input tensors.
    InputCiphertexts = 1,
    /// Encrypted outputs (`fhec run`): groups are the plan's output tensors.
    OutputCiphertexts = 2,
    PublicKey = 3,
    EvaluationKeys = 4,
    SecretKey = 5,
}

impl FileKind {
    pub fn name(self) -> &'static str {
        match self {
            FileKind::InputCiphertexts => "encrypted inputs",
            FileKind::OutputCiphertexts => "encrypted outputs",
            FileKind::PublicKey => "public key",
            FileKind::EvaluationKeys => "evaluation keys",
            FileKind::SecretKey => "secret key",
        }
    }
    fn from_u8(b: u8) -> Option<Self> {
        [
            FileKind::InputCiphertexts,
            FileKind::OutputCiphertexts,
            FileKind::PublicKey,
            FileKind::EvaluationKeys,
            FileKind::SecretKey,
        ]
        .into_iter()
        .find(|k| *k as u8 == b)
    }
}

/// Which keygen a file belongs to: the public key's seed prefix (random per keygen, public). Keys and
/// ciphertexts of one key set carry the same id; all zero means "not bound to a key set" (files
/// written through the id-less helpers), which the checks accept.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct KeySetId(pub [u8; 16]);

impl KeySetId {
    pub const UNBOUND: KeySetId = KeySetId([0; 16]);

    pub fn of(public: &PublicKey) -> Self {
        let mut id = [0u8; 16];
        id.copy_from_slice(&public.seed[..16]);
        KeySetId(id)
    }

    /// Whether files with ids `self` and `other` may be used together.
    pub fn agrees_with(self, other: KeySetId) -> bool {
        self == KeySetId::UNBOUND || other == KeySetId::UNBOUND || self == other
    }

    /// Refuses `found` (in `file`) unless it agrees with `self` (from `reference`).
    pub fn check(self, reference: &str, found: KeySetId, file: &str) -> Result<(), ExecError> {
        if self.agrees_with(found) {
            return Ok(());
        }
        Err(ExecError::BadFile {
            file: file.to_string(),
            what: format!(
                "made under the keys of another keygen (key set {found}, {reference} has {self}); \
                 use the files of one `fhec keygen` run together"
            ),
        })
    }
}

impl std::fmt::Display for KeySetId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0[..4].iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

/// Streaming word-wise FNV-1a (eight bytes per step; a tail shorter than a word byte by byte).
#[derive(Clone, Copy)]
struct Checksum {
    hash: u64,
    pending: [u8; 8],
    pending_len: usize,
}

impl Checksum {
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    fn new() -> Self {
        Self {
            hash: 0xcbf2_9ce4_8422_2325,
            pending: [0; 8],
            pending_len: 0,
        }
    }
    fn word(&mut self, w: [u8; 8]) {
        self.hash = (self.hash ^ u64::from_le_bytes(w)).wrapping_mul(Self::PRIME);
    }
    fn update(&mut self, mut bytes: &[u8]) {
        if self.pending_len > 0 {
            let take = (8 - self.pending_len).min(bytes.len());
            self.pending[self.pending_len..self.pending_len + take].copy_from_slice(&bytes[..take]);
            self.pending_len += take;
            bytes = &bytes[take..];
            if self.pending_len < 8 {
                return;
            }
            self.word(self.pending);
            self.pending_len = 0;
        }
        let mut words = bytes.chunks_exact(8);
        for w in &mut words {
            let mut a = [0u8; 8];
            a.copy_from_slice(w);
            self.word(a);
        }
        let rest = words.remainder();
        self.pending[..rest.len()].copy_from_slice(rest);
        self.pending_len = rest.len();
    }
    fn finish(mut self) -> u64 {
        for &b in &self.pending[..self.pending_len] {
            self.hash = (self.hash ^ u64::from(b)).wrapping_mul(Self::PRIME);
        }
        self.pending_len = 0;
        self.hash
    }
    fn of(bytes: &[u8]) -> u64 {
        let mut c = Self::new();
        c.update(bytes);
        c.finish()
    }
}

/// One item of a container: its tag (a key's Galois element, or its position) and bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Item {
    pub tag: u64,
    pub bytes: Vec<u8>,
}

impl Item {
    /// Items tagged by position.
    pub fn numbered(items: Vec<Vec<u8>>) -> Vec<Item> {
        items
            .into_iter()
            .enumerate()
            .map(|(i, bytes)| Item {
                tag: i as u64,
                bytes,
            })
            .collect()
    }
}

/// Writes a container item by item (so that large items need not be held together).
#[derive(Debug)]
pub struct ContainerWriter<W: Write> {
    out: W,
    head: Vec<u8>,
    groups: Vec<Vec<(u64, u64, u64)>>,
    written: u64,
}

impl<W: Write> ContainerWriter<W> {
    pub fn new(mut out: W, kind: FileKind, plan: &Plan, keyset: KeySetId) -> std::io::Result<Self> {
        let fp = plan.model_fingerprint.as_bytes();
        let fp = &fp[..fp.len().min(u16::MAX as usize)];
        let mut head = Vec::with_capacity(fp.len() + 32);
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&CONTAINER_VERSION.to_le_bytes());
        head.push(kind as u8);
        head.extend_from_slice(&keyset.0);
        head.extend_from_slice(&(fp.len() as u16).to_le_bytes());
        head.extend_from_slice(fp);
        out.write_all(&head)?;
        let written = head.len() as u64;
        Ok(Self {
            out,
            head,
            groups: Vec::new(),
            written,
        })
    }

    /// Starts the next group; items go into the latest group.
    pub fn group(&mut self) {
        self.groups.push(Vec::new());
    }

    pub fn item(&mut self, tag: u64, bytes: &[u8]) -> std::io::Result<()> {
        if self.groups.is_empty() {
            self.group();
        }
        self.out.write_all(bytes)?;
        self.written += bytes.len() as u64;
        if let Some(g) = self.groups.last_mut() {
            g.push((tag, bytes.len() as u64, Checksum::of(bytes)));
        }
        Ok(())
    }

    /// Writes the index and trailer; returns the output and the file's size.
    pub fn finish(mut self) -> std::io::Result<(W, u64)> {
        let mut index = Vec::new();
        index.extend_from_slice(&(self.groups.len() as u32).to_le_bytes());
        for g in &self.groups {
            index.extend_from_slice(&(g.len() as u32).to_le_bytes());
            for &(tag, len, sum) in g {
                index.extend_from_slice(&tag.to_le_bytes());
                index.extend_from_slice(&len.to_le_bytes());
                index.extend_from_slice(&sum.to_le_bytes());
            }
        }
        let index_offset = self.written.to_le_bytes();
        let mut sum = Checksum::new();
        sum.update(&self.head);
        sum.update(&index);
        sum.update(&index_offset);
        self.out.write_all(&index)?;
        self.out.write_all(&index_offset)?;
        self.out.write_all(&sum.finish().to_le_bytes())?;
        self.out.flush()?;
        let size = self.written + index.len() as u64 + 16;
        Ok((self.out, size))
    }
}

/// Serialises `groups` of items under the plan's fingerprint and the key set's id.
pub fn write_container_in(
    kind: FileKind,
    plan: &Plan,
    keyset: KeySetId,
    groups: &[Vec<Item>],
) -> Vec<u8> {
    let total: usize = groups.iter().flatten().map(|i| i.bytes.len() + 24).sum();
    let out = Vec::with_capacity(total + plan.model_fingerprint.len() + 64);
    let written = (|| {
        let mut w = ContainerWriter::new(out, kind, plan, keyset)?;
        for g in groups {
            w.group();
            for item in g {
                w.item(item.tag, &item.bytes)?;
            }
        }
        w.finish()
    })();
    // Writing to a Vec cannot fail.
    written.map(|(buf, _)| buf).unwrap_or_default()
}

/// As [`write_container_in`], not bound to a key set.
pub fn write_container(kind: FileKind, plan: &Plan, groups: &[Vec<Item>]) -> Vec<u8> {
    write_container_in(kind, plan, KeySetId::UNBOUND, groups)
}

/// Where a container's bytes come from.
#[derive(Debug)]
enum Source {
    File(File),
    Memory(Vec<u8>),
}

impl Source {
    fn size(&self) -> std::io::Result<u64> {
        match self {
            Source::File(f) => Ok(f.metadata()?.len()),
            Source::Memory(b) => Ok(b.len() as u64),
        }
    }
    fn read_at(&self, offset: u64, buf: &mut [u8]) -> std::io::Result<()> {
        match self {
            Source::File(f) => f.read_exact_at(buf, offset),
            Source::Memory(b) => {
                let start = usize::try_from(offset).ok().filter(|&s| s <= b.len());
                match start.and_then(|s| b.get(s..s + buf.len())) {
                    Some(src) => {
                        buf.copy_from_slice(src);
                        Ok(())
                    }
                    None => Err(std::io::ErrorKind::UnexpectedEof.into()),
                }
            }
        }
    }
    fn read_vec(&self, offset: u64, len: u64) -> std::io::Result<Vec<u8>> {
        let len = usize::try_from(len).map_err(|_| std::io::ErrorKind::InvalidData)?;
        let mut buf = vec![0u8; len];
        self.read_at(offset, &mut buf)?;
        Ok(buf)
    }
}

/// One item of a container as a source of its own (offsets from the item's first byte).
struct ItemView<'a> {
    src: &'a Source,
    offset: u64,
    len: u64,
}

impl ReadAt for ItemView<'_> {
    fn size(&self) -> u64 {
        self.len
    }
    fn read_exact_at(&self, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
        // Never past the item's end, into the next item or the index.
        if offset.saturating_add(buf.len() as u64) > self.len {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        self.src.read_at(self.offset + offset, buf)
    }
}

/// How errors name a switching key of the file.
fn key_label(tag: u64) -> String {
    if tag == RELINEARIZATION_TAG {
        "the relinearisation key".into()
    } else {
        format!("the Galois key for element {tag}")
    }
}

/// Where one item lies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Entry {
    tag: u64,
    offset: u64,
    len: u64,
    checksum: u64,
}

/// A container's head and index, checked.
#[derive(Debug)]
struct Index {
    keyset: KeySetId,
    groups: Vec<Vec<Entry>>,
}

fn bad(file: &str, what: impl Into<String>) -> ExecError {
    ExecError::BadFile {
        file: file.to_string(),
        what: what.into(),
    }
}

fn io_err(file: &str) -> impl Fn(std::io::Error) -> ExecError + '_ {
    move |e| bad(file, io_what(&e))
}

fn io_what(e: &std::io::Error) -> String {
    if e.kind() == std::io::ErrorKind::UnexpectedEof {
        "truncated: the file is incomplete; make it again".into()
    } else {
        format!("cannot read: {e}")
    }
}

fn le_u16(b: &[u8]) -> u16 {
    u16::from_le_bytes([b[0], b[1]])
}
fn le_u32(b: &[u8]) -> u32 {
    u32::from_le_bytes([b[0], b[1], b[2], b[3]])
}
fn le_u64(b: &[u8]) -> u64 {
    let mut w = [0u8; 8];
    w.copy_from_slice(&b[..8]);
    u64::from_le_bytes(w)
}

/// Fixed part of the head: magic, version, kind, key set id, fingerprint length.
const HEAD_FIXED: usize = 8 + 2 + 1 + 16 + 2;

impl Index {
    /// Reads and checks head, index and trailer: magic, version, kind, checksum, then the plan's
    /// fingerprint, then that the items exactly fill the body.
    fn read(src: &Source, kind: FileKind, plan: &Plan, file: &str) -> Result<Self, ExecError> {
        let size = src.size().map_err(io_err(file))?;
        let mut fixed = [0u8; HEAD_FIXED];
        if size < 8 || src.read_at(0, &mut fixed[..8]).is_err() || &fixed[..8] != MAGIC {
            return Err(bad(
                file,
                format!("not an fhec {} file (bad magic bytes)", kind.name()),
            ));
        }
        src.read_at(0, &mut fixed).map_err(io_err(file))?;
        let version = le_u16(&fixed[8..]);
        if version != CONTAINER_VERSION {
            return Err(bad(
                file,
                format!(
                    "container version {version} is not supported (this fhec reads version \
                     {CONTAINER_VERSION}); make the file again with this fhec (`fhec keygen`, \
                     `fhec encrypt`)"
                ),
            ));
        }
        match FileKind::from_u8(fixed[10]) {
            Some(k) if k == kind => {}
            Some(k) => {
                return Err(bad(
                    file,
                    format!("holds {}, expected {}", k.name(), kind.name()),
                ))
            }
            None => return Err(bad(file, format!("unknown content kind {}", fixed[10]))),
        }
        let mut keyset = [0u8; 16];
        keyset.copy_from_slice(&fixed[11..27]);
        let head_len = (HEAD_FIXED + le_u16(&fixed[27..]) as usize) as u64;
        if size < head_len + 16 + 4 {
            return Err(bad(file, "truncated: no index; the file is incomplete"));
        }
        let head = src.read_vec(0, head_len).map_err(io_err(file))?;
        let trailer = src.read_vec(size - 16, 16).map_err(io_err(file))?;
        let index_offset = le_u64(&trailer);
        if index_offset < head_len || index_offset > size - 16 {
            return Err(bad(
                file,
                "checksum mismatch: the file is corrupt or truncated; make it again",
            ));
        }
        let index = src
            .read_vec(index_offset, size - 16 - index_offset)
            .map_err(io_err(file))?;
        let mut sum = Checksum::new();
        sum.update(&head);
        sum.update(&index);
        sum.update(&trailer[..8]);
        if sum.finish() != le_u64(&trailer[8..]) {
            return Err(bad(
                file,
                "checksum mismatch: the file is corrupt or truncated; make it again",
            ));
        }
        let fp = String::from_utf8_lossy(&head[HEAD_FIXED..]).to_string();
        if fp != plan.model_fingerprint {
            return Err(ExecError::PlanMismatch {
                file: file.to_string(),
                expected: plan.model_fingerprint.clone(),
                found: fp,
            });
        }
        // The checksum held: the index is as written, so its structure only needs bounds checks.
        let mut at = 0usize;
        let mut take = |n: usize| -> Result<&[u8], ExecError> {
            let s = index
                .get(at..at + n)
                .ok_or_else(|| bad(file, "the item index is cut short"))?;
            at += n;
            Ok(s)
        };
        let groups_len = le_u32(take(4)?) as usize;
        let mut groups = Vec::with_capacity(groups_len.min(1 << 10));
        let mut offset = head_len;
        for _ in 0..groups_len {
            let items = le_u32(take(4)?) as usize;
            let mut g = Vec::with_capacity(items.min(1 << 16));
            for _ in 0..items {
                let e = take(24)?;
                let (tag, len, checksum) = (le_u64(e), le_u64(&e[8..]), le_u64(&e[16..]));
                g.push(Entry {
                    tag,
                    offset,
                    len,
                    checksum,
                });
                offset = offset
                    .checked_add(len)
                    .ok_or_else(|| bad(file, "item sizes overflow"))?;
            }
            groups.push(g);
        }
        if at != index.len() || offset != index_offset {
            return Err(bad(
                file,
                "the item index does not match the body; the file is corrupt",
            ));
        }
        Ok(Self {
            keyset: KeySetId(keyset),
            groups,
        })
    }

    /// Checks every item's checksum, reading the body once in chunks (nothing is kept).
    fn check_items(&self, src: &Source, file: &str) -> Result<(), ExecError> {
        let mut buf = vec![0u8; CHECK_CHUNK];
        for e in self.groups.iter().flatten() {
            let mut sum = Checksum::new();
            let mut done = 0u64;
            while done < e.len {
                let n = (e.len - done).min(CHECK_CHUNK as u64) as usize;
                src.read_at(e.offset + done, &mut buf[..n])
                    .map_err(io_err(file))?;
                sum.update(&buf[..n]);
                done += n as u64;
            }
            if sum.finish() != e.checksum {
                return Err(item_corrupt(file, e.tag));
            }
        }
        Ok(())
    }
}

fn item_corrupt(file: &str, tag: u64) -> ExecError {
    bad(
        file,
        format!("item {tag} fails its checksum: the file is corrupt; make it again"),
    )
}

/// Reads one item and checks its checksum.
fn read_item(src: &Source, e: &Entry, file: &str) -> Result<Vec<u8>, ExecError> {
    let bytes = src.read_vec(e.offset, e.len).map_err(io_err(file))?;
    if Checksum::of(&bytes) != e.checksum {
        return Err(item_corrupt(file, e.tag));
    }
    Ok(bytes)
}

/// A whole container in memory: its key set and its groups of items.
#[derive(Debug)]
pub struct Container {
    pub keyset: KeySetId,
    pub groups: Vec<Vec<Item>>,
}

/// Parses a container, checking magic, version, kind, checksums and plan fingerprint.
pub fn read_container_in(
    bytes: &[u8],
    kind: FileKind,
    plan: &Plan,
    file: &str,
) -> Result<Container, ExecError> {
    let src = Source::Memory(bytes.to_vec());
    let index = Index::read(&src, kind, plan, file)?;
    let groups = index
        .groups
        .iter()
        .map(|g| {
            g.iter()
                .map(|e| {
                    Ok(Item {
                        tag: e.tag,
                        bytes: read_item(&src, e, file)?,
                    })
                })
                .collect::<Result<Vec<_>, ExecError>>()
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Container {
        keyset: index.keyset,
        groups,
    })
}

/// The groups of a container (see [`read_container_in`]).
pub fn read_container(
    bytes: &[u8],
    kind: FileKind,
    plan: &Plan,
    file: &str,
) -> Result<Vec<Vec<Item>>, ExecError> {
    Ok(read_container_in(bytes, kind, plan, file)?.groups)
}

/// Ciphertexts `[tensor][ct]` as a file of the given kind, made under key set `keyset`.
pub fn ciphertexts_to_bytes_in(
    kind: FileKind,
    plan: &Plan,
    keyset: KeySetId,
    cts: &[Vec<Ciphertext>],
) -> Vec<u8> {
    let groups: Vec<Vec<Item>> = cts
        .iter()
        .map(|g| Item::numbered(g.iter().map(Ciphertext::to_bytes).collect()))
        .collect();
    write_container_in(kind, plan, keyset, &groups)
}

/// As [`ciphertexts_to_bytes_in`], not bound to a key set.
pub fn ciphertexts_to_bytes(kind: FileKind, plan: &Plan, cts: &[Vec<Ciphertext>]) -> Vec<u8> {
    ciphertexts_to_bytes_in(kind, plan, KeySetId::UNBOUND, cts)
}

/// Reads ciphertexts `[tensor][ct]` with their key set, and checks their count against the plan's
/// inputs or outputs.
pub fn ciphertexts_from_bytes_in(
    kind: FileKind,
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<(KeySetId, Vec<Vec<Ciphertext>>), ExecError> {
    let Container { keyset, groups } = read_container_in(bytes, kind, plan, file)?;
    let sigs = match kind {
        FileKind::OutputCiphertexts => &plan.outputs,
        _ => &plan.inputs,
    };
    let expected: Vec<usize> = sigs.iter().map(|s| s.cts.len()).collect();
    let got: Vec<usize> = groups.iter().map(Vec::len).collect();
    if expected != got {
        return Err(bad(
            file,
            format!(
                "holds {got:?} ciphertexts per tensor, the plan's {} need {expected:?}",
                kind.name()
            ),
        ));
    }
    let cts = groups
        .iter()
        .map(|g| {
            g.iter()
                .map(|item| Ciphertext::from_bytes(params, &item.bytes).map_err(ckks_err(file)))
                .collect()
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((keyset, cts))
}

/// As [`ciphertexts_from_bytes_in`], without the key set.
pub fn ciphertexts_from_bytes(
    kind: FileKind,
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<Vec<Vec<Ciphertext>>, ExecError> {
    Ok(ciphertexts_from_bytes_in(kind, plan, params, bytes, file)?.1)
}

fn ckks_err(file: &str) -> impl Fn(crate::error::RuntimeError) -> ExecError + '_ {
    move |e| bad(file, e.to_string())
}

fn single(c: Container, file: &str) -> Result<(KeySetId, Vec<u8>), ExecError> {
    let mut it = c.groups.into_iter().flatten();
    match (it.next(), it.next()) {
        (Some(b), None) => Ok((c.keyset, b.bytes)),
        _ => Err(bad(file, "expected exactly one key")),
    }
}

/// Public and secret key files, bound to their key set.
pub fn public_key_to_bytes(plan: &Plan, key: &PublicKey) -> Vec<u8> {
    write_container_in(
        FileKind::PublicKey,
        plan,
        KeySetId::of(key),
        &[Item::numbered(vec![key.to_bytes()])],
    )
}
pub fn secret_key_to_bytes(plan: &Plan, keyset: KeySetId, key: &SecretKey) -> Vec<u8> {
    write_container_in(
        FileKind::SecretKey,
        plan,
        keyset,
        &[Item::numbered(vec![key.to_bytes()])],
    )
}

pub fn public_key_from_bytes(
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<PublicKey, ExecError> {
    let (_, b) = single(
        read_container_in(bytes, FileKind::PublicKey, plan, file)?,
        file,
    )?;
    PublicKey::from_bytes(params, &b).map_err(ckks_err(file))
}

pub fn secret_key_from_bytes(
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<(KeySetId, SecretKey), ExecError> {
    let (keyset, b) = single(
        read_container_in(bytes, FileKind::SecretKey, plan, file)?,
        file,
    )?;
    Ok((
        keyset,
        SecretKey::from_bytes(params, &b).map_err(ckks_err(file))?,
    ))
}

/// One evaluation key as keygen hands it over.
#[derive(Debug)]
pub enum EvalKey {
    Relinearization(SwitchingKey),
    /// A rotation or the conjugation key, by Galois element.
    Galois(u64, SwitchingKey),
    /// The bootstrapping encapsulation keys (last: they form the file's second group).
    Encapsulation(EncapsulationKeys),
}

/// The item bytes of one switching key: a single-key `EvaluationKeys` CKKS file.
fn switching_key_item(fingerprint: u64, tag: u64, key: SwitchingKey) -> Vec<u8> {
    let mut single = EvaluationKeys {
        fingerprint,
        relin: None,
        galois: BTreeMap::new(),
    };
    if tag == RELINEARIZATION_TAG {
        single.relin = Some(key);
    } else {
        single.galois.insert(tag, key);
    }
    single.to_bytes()
}

/// Writes an evaluation-keys file key by key: to a temporary file next to `path`, renamed over it by
/// [`EvalKeysWriter::finish`] (dropped unfinished, the temporary file is removed).
#[derive(Debug)]
pub struct EvalKeysWriter {
    writer: Option<ContainerWriter<BufWriter<File>>>,
    params: Parameters,
    tmp: PathBuf,
    path: PathBuf,
    in_encapsulation: bool,
    /// Set once the complete file is renamed into place; until then, dropping removes the temporary.
    renamed: bool,
}

impl EvalKeysWriter {
    pub fn create(
        path: &Path,
        plan: &Plan,
        params: &Parameters,
        keyset: KeySetId,
    ) -> Result<Self, ExecError> {
        let shown = path.display().to_string();
        let tmp = temporary_path(path);
        let file = File::create(&tmp).map_err(|e| bad(&shown, format!("cannot create: {e}")))?;
        let mut writer = Self {
            writer: None,
            params: params.clone(),
            tmp,
            path: path.to_path_buf(),
            in_encapsulation: false,
            renamed: false,
        };
        let mut w =
            ContainerWriter::new(BufWriter::new(file), FileKind::EvaluationKeys, plan, keyset)
                .map_err(|e| bad(&shown, format!("cannot write: {e}")))?;
        w.group();
        writer.writer = Some(w);
        Ok(writer)
    }

    /// Serialises and writes one key (consumed: nothing is kept).
    pub fn add(&mut self, key: EvalKey) -> Result<(), ExecError> {
        let shown = self.path.display().to_string();
        let Some(w) = self.writer.as_mut() else {
            return Err(bad(&shown, "written after finishing"));
        };
        let (tag, bytes) = match key {
            EvalKey::Relinearization(k) => (
                RELINEARIZATION_TAG,
                switching_key_item(self.params.fingerprint(), RELINEARIZATION_TAG, k),
            ),
            EvalKey::Galois(g, k) => (g, switching_key_item(self.params.fingerprint(), g, k)),
            EvalKey::Encapsulation(e) => {
                if self.in_encapsulation {
                    return Err(bad(&shown, "two sets of encapsulation keys"));
                }
                self.in_encapsulation = true;
                w.group();
                (0, e.to_bytes(&self.params))
            }
        };
        if self.in_encapsulation && tag != 0 {
            return Err(bad(
                &shown,
                "a switching key after the encapsulation keys (they come last)",
            ));
        }
        w.item(tag, &bytes)
            .map_err(|e| bad(&shown, format!("cannot write: {e}")))
    }

    /// Completes the file and renames it into place; returns its size.
    pub fn finish(mut self) -> Result<u64, ExecError> {
        let shown = self.path.display().to_string();
        let w = self
            .writer
            .take()
            .ok_or_else(|| bad(&shown, "finished twice"))?;
        let io = |e: std::io::Error| bad(&shown, format!("cannot write: {e}"));
        let (buf, size) = w.finish().map_err(io)?;
        let file = buf.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        self.renamed = true;
        Ok(size)
    }
}

impl Drop for EvalKeysWriter {
    fn drop(&mut self) {
        if !self.renamed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// A temporary name in `path`'s directory (same file system, so the rename is atomic).
pub fn temporary_path(path: &Path) -> PathBuf {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "out".into());
    dir.join(format!(".{name}.tmp{}", std::process::id()))
}

/// The server's view of an evaluation-keys file: the index checked at open (every item's checksum
/// too), keys read one at a time when asked for. It holds no secret: the file has none.
#[derive(Debug)]
pub struct EvalKeyFile {
    src: Source,
    name: String,
    params: Parameters,
    keyset: KeySetId,
    /// Switching keys by tag (0: relinearisation, else Galois element).
    keys: BTreeMap<u64, Entry>,
    encapsulation: Option<Entry>,
}

impl EvalKeyFile {
    /// Opens `path` for `plan`: refuses another plan's keys, a truncated or corrupt file, and a
    /// bootstrapping plan's keys without the bootstrapping section.
    pub fn open(path: &Path, plan: &Plan, params: &Parameters) -> Result<Self, ExecError> {
        let name = path.display().to_string();
        let file = File::open(path).map_err(|e| bad(&name, format!("cannot open: {e}")))?;
        Self::from_source(Source::File(file), name, plan, params)
    }

    /// The same over a file's bytes in memory.
    pub fn from_bytes(
        bytes: Vec<u8>,
        plan: &Plan,
        params: &Parameters,
        name: &str,
    ) -> Result<Self, ExecError> {
        Self::from_source(Source::Memory(bytes), name.to_string(), plan, params)
    }

    fn from_source(
        src: Source,
        name: String,
        plan: &Plan,
        params: &Parameters,
    ) -> Result<Self, ExecError> {
        let index = Index::read(&src, FileKind::EvaluationKeys, plan, &name)?;
        index.check_items(&src, &name)?;
        let shape: Vec<usize> = index.groups.iter().map(Vec::len).collect();
        let (keys, encapsulation) = match index.groups.as_slice() {
            [k] => (k, None),
            [k, e] if e.len() == 1 => (k, Some(e[0])),
            _ => {
                return Err(bad(
                    &name,
                    format!(
                        "holds {shape:?} items per group, expected the switching keys and at most \
                         one bootstrapping section"
                    ),
                ))
            }
        };
        let mut by_tag = BTreeMap::new();
        for e in keys {
            if by_tag.insert(e.tag, *e).is_some() {
                return Err(bad(&name, format!("key {} appears twice", e.tag)));
            }
        }
        let bootstraps = plan
            .instrs
            .iter()
            .any(|i| matches!(i.op, CtOp::Bootstrap { .. }));
        if bootstraps && encapsulation.is_none() {
            return Err(bad(
                &name,
                "the evaluation keys hold no bootstrapping keys: re-run fhec keygen for this plan",
            ));
        }
        Ok(Self {
            src,
            name,
            params: params.clone(),
            keyset: index.keyset,
            keys: by_tag,
            encapsulation,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn keyset(&self) -> KeySetId {
        self.keyset
    }

    /// Whether the file holds the key with this tag.
    pub fn has(&self, tag: u64) -> bool {
        self.keys.contains_key(&tag)
    }

    /// Tags of every switching key in the file.
    pub fn tags(&self) -> impl Iterator<Item = u64> + '_ {
        self.keys.keys().copied()
    }

    /// Bytes the key with this tag takes on disk (its uniform half is a seed there).
    pub fn stored_bytes(&self, tag: u64) -> u64 {
        self.keys.get(&tag).map_or(0, |e| e.len)
    }

    /// Reads the switching key with this tag.
    pub fn load(&self, tag: u64) -> Result<SwitchingKey, ExecError> {
        self.load_up_to(tag, None)
    }

    /// Reads the switching key with this tag, cut to ciphertext levels <= `level` if it serves
    /// higher ones (the same key as [`truncate_key`] of the whole one; the limbs beyond are neither
    /// parsed nor expanded). The item is checked once, by the CKKS file's own checksum over the same
    /// bytes (the container's item checksum, checked for every item at open, would read them again).
    pub fn load_up_to(&self, tag: u64, level: Option<usize>) -> Result<SwitchingKey, ExecError> {
        let entry = self.keys.get(&tag).ok_or_else(|| {
            bad(
                &self.name,
                format!(
                    "holds no {}; re-run fhec keygen for this plan",
                    if tag == RELINEARIZATION_TAG {
                        "relinearisation key".to_string()
                    } else {
                        format!("Galois key for element {tag}")
                    }
                ),
            )
        })?;
        // A version-4 item is read table first and then only the limbs the cut keeps, each checked by
        // its own checksum; a version-3 one is read whole and checked by its CKKS file's checksum.
        let item = ItemView {
            src: &self.src,
            offset: entry.offset,
            len: entry.len,
        };
        let label = key_label(tag);
        let mut one =
            EvaluationKeys::read_up_to(&self.params, &item, level).map_err(|e| match e {
                KeyReadError::Io(e) => bad(&self.name, format!("{label}: {}", io_what(&e))),
                KeyReadError::Format(e) => bad(&self.name, format!("{label}: {e}")),
            })?;
        let key = if tag == RELINEARIZATION_TAG {
            one.galois.is_empty().then_some(one.relin.take()).flatten()
        } else {
            one.galois
                .remove(&tag)
                .filter(|_| one.relin.is_none() && one.galois.is_empty())
        };
        key.ok_or_else(|| {
            bad(
                &self.name,
                format!("item {tag} does not hold exactly the key its index names"),
            )
        })
    }

    /// Reads the keys with these tags (those the file lacks are skipped) into one key set.
    pub fn load_set(
        &self,
        tags: impl IntoIterator<Item = u64>,
    ) -> Result<EvaluationKeys, ExecError> {
        self.load_set_up_to(tags.into_iter().map(|t| (t, None)))
    }

    /// [`EvalKeyFile::load_set`] with each key cut to its level (`None`: as stored), each right after
    /// it is read (so that no more than the cut keys and the loads in flight are held).
    pub fn load_set_up_to(
        &self,
        tags: impl IntoIterator<Item = (u64, Option<usize>)>,
    ) -> Result<EvaluationKeys, ExecError> {
        let mut keys = EvaluationKeys {
            fingerprint: self.params.fingerprint(),
            relin: None,
            galois: BTreeMap::new(),
        };
        // In parallel: expanding each key's seeded half is most of a load.
        let tags: Vec<(u64, Option<usize>)> =
            tags.into_iter().filter(|&(t, _)| self.has(t)).collect();
        let loaded = tags
            .into_par_iter()
            .map(|(tag, level)| Ok((tag, self.load_up_to(tag, level)?)))
            .collect::<Result<Vec<_>, ExecError>>()?;
        for (tag, k) in loaded {
            if tag == RELINEARIZATION_TAG {
                keys.relin = Some(k);
            } else {
                keys.galois.insert(tag, k);
            }
        }
        Ok(keys)
    }

    /// Every switching key in the file.
    pub fn load_all(&self) -> Result<EvaluationKeys, ExecError> {
        self.load_set(self.keys.keys().copied().collect::<Vec<_>>())
    }

    /// The bootstrapping section, if the file has one.
    pub fn load_encapsulation(&self) -> Result<Option<EncapsulationKeys>, ExecError> {
        self.encapsulation
            .map(|e| {
                let bytes = read_item(&self.src, &e, &self.name)?;
                EncapsulationKeys::from_bytes(&self.params, &bytes).map_err(ckks_err(&self.name))
            })
            .transpose()
    }
}

/// `key` for ciphertexts at levels <= `level` only: the q limbs 0..=level of the first
/// `digits_at(level)` digits, with every P limb. A key switch at such a level reads nothing else of
/// the key (each digit is b_d = -a_d s + e_d + P [d's CRT idempotent] s' limb by limb, and the digits
/// are the same alpha-prime groups at every level), so the cut key gives the same ciphertexts; it is
/// what keygen makes for that level but for the randomness. A key already at or below `level` is
/// returned as it is. Why: the file holds each key once, at the highest level any user needs it (a
/// rotation the plan uses at level 10 and a circuit of another phase at 27), and the server holding
/// it for the plan alone needs only the plan's limbs.
pub fn truncate_key(params: &Parameters, key: SwitchingKey, level: usize) -> SwitchingKey {
    if key.max_level() <= level {
        return key;
    }
    let digits = params.digits_at(level).min(key.digits());
    let cut = |polys: &[crate::ring::poly::RnsPoly]| -> Vec<crate::ring::poly::RnsPoly> {
        polys[..digits]
            .iter()
            .map(|p| p.q_prefix_with_p(level + 1))
            .collect()
    };
    SwitchingKey {
        seed: key.seed,
        b: cut(&key.b),
        a: cut(&key.a),
    }
}

/// The evaluation-keys file with the bootstrapping section when `bootstrap` is given, in memory.
pub fn eval_keys_with_bootstrap_to_bytes(
    plan: &Plan,
    params: &Parameters,
    keys: &EvaluationKeys,
    bootstrap: Option<&EncapsulationKeys>,
) -> Vec<u8> {
    switching_keys_file(plan, keys, bootstrap.map(|b| b.to_bytes(params)))
}

fn switching_keys_file(plan: &Plan, keys: &EvaluationKeys, bootstrap: Option<Vec<u8>>) -> Vec<u8> {
    let mut switching: Vec<Item> = Vec::new();
    if let Some(k) = &keys.relin {
        switching.push(Item {
            tag: RELINEARIZATION_TAG,
            bytes: switching_key_item(keys.fingerprint, RELINEARIZATION_TAG, k.clone()),
        });
    }
    for (&g, k) in &keys.galois {
        switching.push(Item {
            tag: g,
            bytes: switching_key_item(keys.fingerprint, g, k.clone()),
        });
    }
    let mut groups = vec![switching];
    if let Some(b) = bootstrap {
        groups.push(Item::numbered(vec![b]));
    }
    write_container(FileKind::EvaluationKeys, plan, &groups)
}

/// The evaluation keys without a bootstrapping section, in memory.
pub fn eval_keys_to_bytes(plan: &Plan, keys: &EvaluationKeys) -> Vec<u8> {
    switching_keys_file(plan, keys, None)
}

/// Reads a whole evaluation-keys file with its optional bootstrapping section. A plan with a
/// `Bootstrap` instruction needs the section; a plan without one ignores it.
pub fn eval_keys_with_bootstrap_from_bytes(
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<(EvaluationKeys, Option<EncapsulationKeys>), ExecError> {
    let keys = EvalKeyFile::from_bytes(bytes.to_vec(), plan, params, file)?;
    let bootstraps = plan
        .instrs
        .iter()
        .any(|i| matches!(i.op, CtOp::Bootstrap { .. }));
    let boot = if bootstraps {
        keys.load_encapsulation()?
    } else {
        None
    };
    Ok((keys.load_all()?, boot))
}

pub fn eval_keys_from_bytes(
    plan: &Plan,
    params: &Parameters,
    bytes: &[u8],
    file: &str,
) -> Result<EvaluationKeys, ExecError> {
    Ok(eval_keys_with_bootstrap_from_bytes(plan, params, bytes, file)?.0)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, reason = "tests fail by panicking")]
mod tests {
    use super::*;
    use crate::bootstrap::{BootstrapKeyGenerator, BootstrappingKeys};
    use crate::ckks::KeyGenerator;
    use fhec_ir::ckks_params::AllowInsecure;
    use fhec_ir::plan::{CtId, CtOp, Instr, PLAN_FORMAT_VERSION};

    /// A plan that only matters for its fingerprint and whether it bootstraps (all the files look at).
    fn plan(params: &Parameters, bootstraps: bool, fingerprint: &str) -> Plan {
        let instrs = if bootstraps {
            vec![Instr {
                out: CtId(1),
                op: CtOp::bootstrap(CtId(0)),
                level: 0,
                log_scale: 0.0,
                node: None,
                free_after: Vec::new(),
            }]
        } else {
            Vec::new()
        };
        Plan {
            format_version: PLAN_FORMAT_VERSION,
            model_name: "m".into(),
            model_fingerprint: fingerprint.into(),
            source_model: None,
            params: params.literal().clone(),
            bootstrap: None,
            slots: params.slots(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            constants: Vec::new(),
            instrs,
            rotations: Vec::new(),
            needs_conjugation: false,
            blocks: Vec::new(),
            domains: Vec::new(),
            nodes: Vec::new(),
        }
    }

    fn small() -> Parameters {
        Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap()
    }

    #[test]
    fn the_streaming_checksum_is_the_one_shot_checksum_over_any_split() {
        let data: Vec<u8> = (0..1000u32).map(|i| (i * 37 % 251) as u8).collect();
        let whole = Checksum::of(&data);
        for cut in [0, 1, 7, 8, 9, 500, 999, 1000] {
            let mut c = Checksum::new();
            c.update(&data[..cut]);
            c.update(&data[cut..]);
            assert_eq!(c.finish(), whole, "split at {cut}");
        }
        // Byte by byte too.
        let mut c = Checksum::new();
        data.iter().for_each(|b| c.update(std::slice::from_ref(b)));
        assert_eq!(c.finish(), whole);
        assert_ne!(Checksum::of(&data[1..]), whole);
    }

    #[test]
    fn containers_round_trip_and_every_damage_is_an_error() {
        let params = small();
        let p = plan(&params, false, "files-test");
        let groups = vec![
            Item::numbered(vec![vec![1u8; 100], vec![2u8; 3]]),
            vec![Item {
                tag: 77,
                bytes: vec![9u8; 17],
            }],
        ];
        let id = KeySetId([5; 16]);
        let bytes = write_container_in(FileKind::InputCiphertexts, &p, id, &groups);
        let back = read_container_in(&bytes, FileKind::InputCiphertexts, &p, "f").unwrap();
        assert_eq!(back.groups, groups);
        assert_eq!(back.keyset, id);
        // Every truncation and every single flipped bit is refused (never read as other content).
        for cut in 0..bytes.len() {
            assert!(
                read_container_in(&bytes[..cut], FileKind::InputCiphertexts, &p, "f").is_err(),
                "cut at {cut}"
            );
        }
        for at in 0..bytes.len() {
            let mut t = bytes.clone();
            t[at] ^= 0x10;
            assert!(
                read_container_in(&t, FileKind::InputCiphertexts, &p, "f").is_err(),
                "flip at {at}"
            );
        }
        // Wrong kind, another plan, an older layout: each says so.
        let e = read_container_in(&bytes, FileKind::SecretKey, &p, "f").unwrap_err();
        assert!(e.to_string().contains("expected secret key"), "{e}");
        let other = plan(&params, false, "other");
        let e = read_container_in(&bytes, FileKind::InputCiphertexts, &other, "f").unwrap_err();
        assert!(matches!(e, ExecError::PlanMismatch { .. }), "{e}");
        let mut v1 = bytes.clone();
        v1[8..10].copy_from_slice(&1u16.to_le_bytes());
        let e = read_container_in(&v1, FileKind::InputCiphertexts, &p, "f").unwrap_err();
        assert!(
            e.to_string()
                .contains("container version 1 is not supported")
                && e.to_string().contains("fhec keygen"),
            "{e}"
        );
    }

    #[test]
    fn key_sets_agree_unless_both_are_bound_and_differ() {
        let (a, b) = (KeySetId([1; 16]), KeySetId([2; 16]));
        assert!(a.agrees_with(a) && a.agrees_with(KeySetId::UNBOUND));
        assert!(KeySetId::UNBOUND.agrees_with(b));
        let e = a.check("eval.keys", b, "in.ct").unwrap_err().to_string();
        assert!(e.contains("another keygen") && e.contains("in.ct"), "{e}");
    }

    #[test]
    fn the_streamed_key_file_is_the_in_memory_one_and_loads_key_by_key() {
        let params = small();
        let mut kg = KeyGenerator::new(&params).unwrap();
        // No extra rotations: conjugation, relinearisation and the two encapsulation keys (cheap at N = 2^10).
        let BootstrappingKeys {
            mut eval,
            to_sparse,
            from_sparse,
        } = BootstrapKeyGenerator::new(&mut kg)
            .unwrap()
            .generate(&[], 32, 40, false)
            .unwrap();
        let g = crate::ring::automorphism::galois_element_for_rotation(3, params.n());
        eval.galois.insert(g, kg.galois_key_up_to(g, 2));
        let extra = EncapsulationKeys {
            to_sparse,
            from_sparse,
        };
        let boot_plan = plan(&params, true, "files-test");
        let bytes = eval_keys_with_bootstrap_to_bytes(&boot_plan, &params, &eval, Some(&extra));

        // The streaming writer makes the same file.
        let dir = std::env::temp_dir().join(format!("fhec-files-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.keys");
        let mut w = EvalKeysWriter::create(&path, &boot_plan, &params, KeySetId::UNBOUND).unwrap();
        w.add(EvalKey::Relinearization(eval.relin.clone().unwrap()))
            .unwrap();
        for (&g, k) in &eval.galois {
            w.add(EvalKey::Galois(g, k.clone())).unwrap();
        }
        w.add(EvalKey::Encapsulation(extra.clone())).unwrap();
        // Nothing is at the final name before the writer finishes.
        assert!(!path.exists());
        // A writer dropped unfinished (keygen failed) leaves no file behind.
        {
            let other = dir.join("unfinished.keys");
            let mut u =
                EvalKeysWriter::create(&other, &boot_plan, &params, KeySetId::UNBOUND).unwrap();
            u.add(EvalKey::Galois(g, eval.galois[&g].clone())).unwrap();
            drop(u);
            assert!(!other.exists() && !temporary_path(&other).exists());
        }
        let size = w.finish().unwrap();
        let streamed = std::fs::read(&path).unwrap();
        assert_eq!(streamed, bytes);
        assert_eq!(size, bytes.len() as u64);

        let file = EvalKeyFile::open(&path, &boot_plan, &params).unwrap();
        assert_eq!(file.load(g).unwrap(), eval.galois[&g]);
        assert_eq!(
            file.load(RELINEARIZATION_TAG).unwrap(),
            eval.relin.clone().unwrap()
        );
        assert_eq!(file.load_all().unwrap(), eval);
        assert_eq!(file.load_encapsulation().unwrap(), Some(extra.clone()));
        assert!(file.load(5).is_err(), "a key the file does not hold");

        // Truncated or tampered anywhere: refused when the file is opened, before any run.
        for cut in [bytes.len() - 1, bytes.len() - 100, bytes.len() / 2, 40] {
            assert!(
                EvalKeyFile::from_bytes(bytes[..cut].to_vec(), &boot_plan, &params, "e").is_err()
            );
        }
        for at in [60, bytes.len() / 3, bytes.len() - 500, bytes.len() - 20] {
            let mut t = bytes.clone();
            t[at] ^= 1;
            let e = EvalKeyFile::from_bytes(t, &boot_plan, &params, "e").unwrap_err();
            assert!(e.to_string().contains("corrupt"), "flip at {at}: {e}");
        }
        // A file changed under an open reader: the key's read is checked again.
        std::fs::write(&path, {
            let mut t = bytes.clone();
            t[100] ^= 1;
            t
        })
        .unwrap();
        let e = file.load_all().unwrap_err();
        assert!(e.to_string().contains("corrupt"), "{e}");

        // Without the bootstrapping section: fine for a plain plan, refused for a bootstrapping one.
        let plain_plan = plan(&params, false, "files-test");
        let plain = eval_keys_to_bytes(&plain_plan, &eval);
        let (e, b) =
            eval_keys_with_bootstrap_from_bytes(&plain_plan, &params, &plain, "eval.keys").unwrap();
        assert_eq!(e, eval);
        assert!(b.is_none());
        let err = eval_keys_with_bootstrap_from_bytes(&boot_plan, &params, &plain, "eval.keys")
            .unwrap_err()
            .to_string();
        assert!(err.contains("no bootstrapping keys"), "{err}");
        // The section is bound to its parameters.
        let other =
            Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap();
        assert!(EncapsulationKeys::from_bytes(&other, &extra.to_bytes(&params)).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Key files of fhec before version 4 (container items holding version-3 CKKS files) still load, to
    /// the same keys at every cut; a version-4 key file changed under an open reader gives an error that
    /// names the file and the key, whether a kept limb was flipped or the item lost its end; and keys
    /// made for one plan are refused by another.
    #[test]
    fn version_3_key_files_still_load_and_version_4_errors_name_the_file_and_the_key() {
        let params = small();
        let mut kg = KeyGenerator::new(&params).unwrap();
        let keys = kg.evaluation_keys(&[1, 5], false);
        let p = plan(&params, false, "files-test-v3");
        let item = |tag: u64, k: &SwitchingKey, v3: bool| {
            let mut one = EvaluationKeys {
                fingerprint: params.fingerprint(),
                relin: None,
                galois: BTreeMap::new(),
            };
            if tag == RELINEARIZATION_TAG {
                one.relin = Some(k.clone());
            } else {
                one.galois.insert(tag, k.clone());
            }
            if v3 {
                one.to_bytes_v3()
            } else {
                one.to_bytes()
            }
        };
        let items = |v3: bool| {
            let mut items = vec![Item {
                tag: RELINEARIZATION_TAG,
                bytes: item(RELINEARIZATION_TAG, keys.relin.as_ref().unwrap(), v3),
            }];
            for (&g, k) in &keys.galois {
                items.push(Item {
                    tag: g,
                    bytes: item(g, k, v3),
                });
            }
            items
        };
        let v3 = write_container(FileKind::EvaluationKeys, &p, &[items(true)]);
        let v4 = write_container(FileKind::EvaluationKeys, &p, &[items(false)]);
        assert_eq!(
            v4,
            eval_keys_to_bytes(&p, &keys),
            "keygen's file is version 4"
        );
        let (f3, f4) = (
            EvalKeyFile::from_bytes(v3.clone(), &p, &params, "old.keys").unwrap(),
            EvalKeyFile::from_bytes(v4.clone(), &p, &params, "new.keys").unwrap(),
        );
        assert_eq!(f3.load_all().unwrap(), keys);
        let g = *keys.galois.keys().next().unwrap();
        for level in 0..=params.max_level() {
            let want = truncate_key(&params, keys.galois[&g].clone(), level);
            assert_eq!(
                f3.load_up_to(g, Some(level)).unwrap(),
                want,
                "level {level}"
            );
            assert_eq!(
                f4.load_up_to(g, Some(level)).unwrap(),
                want,
                "level {level}"
            );
        }
        // Another plan's keys.
        let other = plan(&params, false, "another model");
        let e = EvalKeyFile::from_bytes(v4.clone(), &other, &params, "new.keys").unwrap_err();
        assert!(matches!(e, ExecError::PlanMismatch { .. }), "{e}");

        // On disk, changed under the open reader (the item checksums were checked at open).
        let dir = std::env::temp_dir().join(format!("fhec-files-v4-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.keys");
        std::fs::write(&path, &v4).unwrap();
        let file = EvalKeyFile::open(&path, &p, &params).unwrap();
        let entry = file.keys[&g];
        // A residue of q limb 0 of digit 0, after the item's table.
        let n = params.n();
        let table = entry.len as usize
            - keys.galois[&g].digits()
                * (keys.galois[&g].max_level() + 1 + params.p().len())
                * n
                * 8;
        let mut t = v4.clone();
        t[entry.offset as usize + table + 8 * 3] ^= 4;
        std::fs::write(&path, &t).unwrap();
        let e = file.load_up_to(g, Some(0)).unwrap_err().to_string();
        assert!(
            e.contains(&path.display().to_string())
                && e.contains(&format!("the Galois key for element {g}"))
                && e.contains("limb 0 of digit 0")
                && e.contains("fails its checksum"),
            "{e}"
        );
        // The relinearisation key, untouched, still loads from the changed file.
        assert_eq!(
            file.load(RELINEARIZATION_TAG).unwrap(),
            keys.relin.clone().unwrap()
        );
        // The file cut short: the last key's limbs are gone.
        let last = *keys.galois.keys().last().unwrap();
        let end = file.keys[&last].offset as usize + 100;
        std::fs::write(&path, &v4[..end]).unwrap();
        let e = file.load(last).unwrap_err().to_string();
        assert!(
            e.contains(&path.display().to_string())
                && e.contains(&format!("the Galois key for element {last}"))
                && e.contains("truncated"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
