//! Emits an unmanaged plan: ciphertext ops without levels, scales, rescales or relinearisations (the
//! later passes insert those). Level and scale fields hold 0 until `manage-scales` fills them.

use fhec_ir::plan::{ConstData, Constant, CtId, CtOp, Instr, Plan, PtId};

/// The flat packing of a tensor in one ciphertext: element e (row-major) at slot e for e < numel,
/// slots numel..period ignorable, the block repeated every `period` slots (a power of two).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Packed {
    pub ct: CtId,
    pub period: usize,
    pub numel: usize,
}

/// Builds the instruction list of a plan.
#[derive(Debug)]
pub struct CircuitBuilder {
    pub plan: Plan,
    next: u32,
    next_hoist: u32,
    node: Option<u32>,
}

impl CircuitBuilder {
    pub fn new(plan: Plan) -> Self {
        let next = plan.instrs.iter().map(|i| i.out.0 + 1).max().unwrap_or(0);
        Self {
            plan,
            next,
            next_hoist: 0,
            node: None,
        }
    }

    /// Sets the IR node that following instructions implement.
    pub fn set_node(&mut self, name: &str) {
        let idx = match self.plan.nodes.iter().position(|n| n == name) {
            Some(i) => i,
            None => {
                self.plan.nodes.push(name.to_string());
                self.plan.nodes.len() - 1
            }
        };
        self.node = u32::try_from(idx).ok();
    }

    /// The id the next emitted instruction gets.
    pub fn next_id(&self) -> u32 {
        self.next
    }

    pub fn emit(&mut self, op: CtOp) -> CtId {
        let out = CtId(self.next);
        self.next += 1;
        self.plan.instrs.push(Instr {
            out,
            op,
            level: 0,
            log_scale: 0.0,
            node: self.node,
            free_after: Vec::new(),
        });
        out
    }

    pub fn constant(&mut self, label: String, data: ConstData) -> PtId {
        self.plan.constants.push(Constant { label, data });
        PtId((self.plan.constants.len() - 1) as u32)
    }

    pub fn new_hoist_group(&mut self) -> u32 {
        self.next_hoist += 1;
        self.next_hoist - 1
    }

    pub fn rotate(&mut self, x: CtId, steps: i64, hoist: Option<u32>) -> CtId {
        let s = steps.rem_euclid(self.plan.slots as i64);
        if s == 0 {
            return x;
        }
        self.emit(CtOp::Rotate { x, steps: s, hoist })
    }

    pub fn add(&mut self, a: CtId, b: CtId) -> CtId {
        self.emit(CtOp::Add { a, b })
    }

    pub fn sub(&mut self, a: CtId, b: CtId) -> CtId {
        self.emit(CtOp::Sub { a, b })
    }

    /// Sum of a list (balanced tree, so additions do not form a long chain); None if empty.
    pub fn sum(&mut self, mut terms: Vec<CtId>) -> Option<CtId> {
        while terms.len() > 1 {
            let mut next = Vec::with_capacity(terms.len().div_ceil(2));
            for pair in terms.chunks(2) {
                next.push(match *pair {
                    [a, b] => self.add(a, b),
                    [a] => a,
                    _ => continue,
                });
            }
            terms = next;
        }
        terms.pop()
    }

    pub fn mul_plain(&mut self, x: CtId, c: PtId) -> CtId {
        self.emit(CtOp::MulPlain {
            x,
            c,
            pt_log_scale: 0.0,
        })
    }

    pub fn add_plain(&mut self, x: CtId, c: PtId) -> CtId {
        self.emit(CtOp::AddPlain { x, c })
    }

    pub fn mul_const(&mut self, x: CtId, value: f64) -> CtId {
        self.emit(CtOp::MulConst {
            x,
            value,
            pt_log_scale: 0.0,
        })
    }

    pub fn add_const(&mut self, x: CtId, value: f64) -> CtId {
        if value == 0.0 {
            return x;
        }
        self.emit(CtOp::AddConst { x, value })
    }

    pub fn mul_ct(&mut self, a: CtId, b: CtId) -> CtId {
        self.emit(CtOp::MulCt { a, b })
    }

    pub fn finish(self) -> Plan {
        self.plan
    }
}
