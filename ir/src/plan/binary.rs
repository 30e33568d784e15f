//! A compact binary container for plans whose constants are too large for JSON to be practical:
//!
//! ```text
//! magic "FHECPLAN" | u32 LE format version | u64 LE header length | header JSON (the plan with every
//! constant's values emptied) | for each constant, in order: its values as f64 LE (real: len values;
//! complex: len real parts then len imaginary parts; runs: for each run start, step, count and its
//! number of values as u64 LE, then its values as f64 LE)
//! ```
//! Constant kinds and sizes are in the header (`data_len`), so the reader knows how much to take.

use serde::{Deserialize, Serialize};

use super::error::PlanError;
use super::format::{ConstData, ConstRun, Plan, PLAN_FORMAT_VERSION};

pub const MAGIC: &[u8; 8] = b"FHECPLAN";

/// How a constant's values are laid out in the data section.
#[derive(Clone, Copy, Serialize, Deserialize)]
enum DataKind {
    Real,
    Complex,
    Runs,
}

#[derive(Serialize, Deserialize)]
struct Header {
    plan: Plan,
    /// (kind, len) for every constant: len values (real, complex) or len runs.
    data_len: Vec<(DataKind, usize)>,
}

fn bad(message: impl Into<String>) -> PlanError {
    PlanError::Binary {
        message: message.into(),
    }
}

/// Encodes the plan (the constants' values go to the data section, not the JSON header).
pub fn to_bytes(plan: &Plan) -> Result<Vec<u8>, PlanError> {
    let data_len: Vec<(DataKind, usize)> = plan
        .constants
        .iter()
        .map(|c| match &c.data {
            ConstData::Real(v) => (DataKind::Real, v.len()),
            ConstData::Complex { re, .. } => (DataKind::Complex, re.len()),
            ConstData::Runs { runs, .. } => (DataKind::Runs, runs.len()),
        })
        .collect();
    let stripped_constants = plan
        .constants
        .iter()
        .map(|c| super::format::Constant {
            label: c.label.clone(),
            data: match c.data {
                ConstData::Real(_) => ConstData::Real(Vec::new()),
                ConstData::Complex { .. } => ConstData::Complex {
                    re: Vec::new(),
                    im: Vec::new(),
                },
                ConstData::Runs { len, .. } => ConstData::Runs {
                    len,
                    runs: Vec::new(),
                },
            },
        })
        .collect();
    // Every field but the constants is cloned (they are small next to the constants' values).
    let stripped = Plan {
        format_version: plan.format_version,
        model_name: plan.model_name.clone(),
        model_fingerprint: plan.model_fingerprint.clone(),
        source_model: plan.source_model.clone(),
        params: plan.params.clone(),
        bootstrap: plan.bootstrap.clone(),
        slots: plan.slots,
        inputs: plan.inputs.clone(),
        outputs: plan.outputs.clone(),
        constants: stripped_constants,
        instrs: plan.instrs.clone(),
        rotations: plan.rotations.clone(),
        needs_conjugation: plan.needs_conjugation,
        blocks: plan.blocks.clone(),
        domains: plan.domains.clone(),
        nodes: plan.nodes.clone(),
    };
    let header = serde_json::to_vec(&Header {
        plan: stripped,
        data_len,
    })
    .map_err(|e| PlanError::Serde {
        message: e.to_string(),
    })?;
    let values: usize = plan.constants.iter().map(|c| c.data.stored_values()).sum();
    let mut out = Vec::with_capacity(header.len() + 20 + values * 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&PLAN_FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    let put_f64s = |out: &mut Vec<u8>, v: &[f64]| {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    };
    for c in &plan.constants {
        match &c.data {
            ConstData::Real(v) => put_f64s(&mut out, v),
            ConstData::Complex { re, im } => {
                put_f64s(&mut out, re);
                put_f64s(&mut out, im);
            }
            ConstData::Runs { runs, .. } => {
                for r in runs {
                    for n in [r.start, r.step, r.count, r.values.len()] {
                        out.extend_from_slice(&(n as u64).to_le_bytes());
                    }
                    put_f64s(&mut out, &r.values);
                }
            }
        }
    }
    Ok(out)
}

fn take<'a>(bytes: &'a [u8], pos: &mut usize, n: usize) -> Result<&'a [u8], PlanError> {
    let end = pos.checked_add(n).ok_or_else(|| bad("length overflow"))?;
    let s = bytes.get(*pos..end).ok_or_else(|| {
        bad(format!(
            "truncated: need {n} bytes at offset {pos}",
            pos = *pos
        ))
    })?;
    *pos = end;
    Ok(s)
}

fn read_f64s(bytes: &[u8], pos: &mut usize, n: usize) -> Result<Vec<f64>, PlanError> {
    let raw = take(
        bytes,
        pos,
        n.checked_mul(8).ok_or_else(|| bad("length overflow"))?,
    )?;
    Ok(raw
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect())
}

fn read_usize(bytes: &[u8], pos: &mut usize) -> Result<usize, PlanError> {
    let raw = take(bytes, pos, 8)?;
    let v = u64::from_le_bytes([
        raw[0], raw[1], raw[2], raw[3], raw[4], raw[5], raw[6], raw[7],
    ]);
    usize::try_from(v).map_err(|_| bad(format!("run field {v} does not fit in usize")))
}

/// True if `bytes` start with the binary magic.
pub fn is_binary(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
}

/// Decodes a plan written by [`to_bytes`].
pub fn from_bytes(bytes: &[u8]) -> Result<Plan, PlanError> {
    let mut pos = 0usize;
    if take(bytes, &mut pos, 8)? != MAGIC {
        return Err(bad("not an fhec plan (bad magic)"));
    }
    let v = take(bytes, &mut pos, 4)?;
    let version = u32::from_le_bytes([v[0], v[1], v[2], v[3]]);
    if version != PLAN_FORMAT_VERSION {
        return Err(PlanError::Version {
            found: version,
            supported: PLAN_FORMAT_VERSION,
        });
    }
    let l = take(bytes, &mut pos, 8)?;
    let header_len = u64::from_le_bytes([l[0], l[1], l[2], l[3], l[4], l[5], l[6], l[7]]);
    let header_len = usize::try_from(header_len).map_err(|_| bad("header too long"))?;
    let header: Header =
        serde_json::from_slice(take(bytes, &mut pos, header_len)?).map_err(|e| {
            PlanError::Serde {
                message: e.to_string(),
            }
        })?;
    let mut plan = header.plan;
    if header.data_len.len() != plan.constants.len() {
        return Err(bad("constant count differs between header and data table"));
    }
    for (c, &(kind, len)) in plan.constants.iter_mut().zip(&header.data_len) {
        c.data = match kind {
            DataKind::Complex => {
                let re = read_f64s(bytes, &mut pos, len)?;
                let im = read_f64s(bytes, &mut pos, len)?;
                ConstData::Complex { re, im }
            }
            DataKind::Real => ConstData::Real(read_f64s(bytes, &mut pos, len)?),
            DataKind::Runs => {
                let ConstData::Runs { len: period, .. } = c.data else {
                    return Err(bad(format!(
                        "constant \"{}\" is runs in the data table but not in the header",
                        c.label
                    )));
                };
                let mut runs = Vec::with_capacity(len.min(bytes.len() / 32));
                for _ in 0..len {
                    let start = read_usize(bytes, &mut pos)?;
                    let step = read_usize(bytes, &mut pos)?;
                    let count = read_usize(bytes, &mut pos)?;
                    let n = read_usize(bytes, &mut pos)?;
                    let values = read_f64s(bytes, &mut pos, n)?;
                    runs.push(ConstRun {
                        start,
                        step,
                        count,
                        values,
                    });
                }
                ConstData::Runs { len: period, runs }
            }
        };
    }
    if pos != bytes.len() {
        return Err(bad(format!("{} trailing bytes", bytes.len() - pos)));
    }
    plan.check_version()?;
    Ok(plan)
}

/// Reads a plan from bytes in either form (binary if it has the magic, else JSON).
pub fn read_any(bytes: &[u8]) -> Result<Plan, PlanError> {
    if is_binary(bytes) {
        from_bytes(bytes)
    } else {
        let text = std::str::from_utf8(bytes)
            .map_err(|e| bad(format!("neither binary nor UTF-8 JSON: {e}")))?;
        Plan::from_json(text)
    }
}
