//! Executor-side fusion of plaintext multiply-accumulate trees (no change to the plan format).
//!
//! The compiler's BSGS linear layers and convolutions emit, per giant step, a balanced tree of additions
//! over plaintext products of one hoist group's rotations: `sum_t rot_t(x) * pt_t` as `MulPlain`s
//! followed by `Add`s. Run one by one, each product copies its ciphertext and each addition writes a
//! new one, with a modular reduction per operation. Fused, the tree is one multiply-accumulate at its
//! root (`ring::accumulate::accumulate_pair`: the products summed in u128 or on the IFMA kernels with
//! one reduction per coefficient, straight into the result): no intermediate ciphertext exists. The sum
//! is the same ciphertext bit for bit (the arithmetic is exact modulo each prime), as long as every
//! product lands on one true scale; when they do not (an addition would relabel an operand), the root
//! evaluates the tree's instructions one by one instead, exactly as unfused.
//!
//! A tree qualifies when every product and every inner addition has exactly one reader, the addition
//! above it (so no intermediate is a plan output, a block marker or read elsewhere), and the plan is in
//! single assignment. Its members (the products and inner additions) become no-ops that the run only
//! retires; their reads of the rotated values and their constants are counted at the root, so that
//! nothing they read is freed or dropped from the plaintext cache before the root runs. The level and
//! scale of every member is still checked against the plan, at the root.
//!
//! Products (session 9). A ciphertext product whose tensor is read only by its relinearisation, whose
//! relinearisation is read only by a rescale, or by one addition (of any degree-1 value at the same
//! level) read only by a rescale, is a `FusedProduct`: the root (the rescale) forms the tensor, adds
//! the addend to its degree-0 and degree-1 parts, key-switches the degree-2 part and divides by P q_l
//! in one ModDown (`Evaluator::mul_relin_rescale_labelled`), instead of a ModDown to Q_l and then a
//! rescale's own transforms. This is the ReLU polynomials' shape (CompG: x^2 then rescaled, c x^3 + x
//! then rescaled). The result is not the unfused ciphertext bit for bit (one rounding division
//! instead of two, so its error is at most the unfused one's), which is why it has its own switch
//! (`PlanExecutor::set_product_fusion`); its scale and every member's level and scale are the
//! unfused run's.
//!
//! Why not the double-hoisted `Evaluator::rotate_mul_plain_sum`: in the small model's plan every such
//! tree sums the rotations of a hoist group that several giant steps share (148 trees of 3-23
//! products, every rotation read by several trees), so a per-tree decomposition would repeat
//! each rotation's key inner product once per giant step, and the products in Q_l P would need every
//! plaintext encoded over 6 more limbs (1.7x the limbs at level 8, where half of the products are).

use std::collections::HashMap;

use fhec_ir::plan::{CtId, CtOp, Plan};

/// A tree of additions over plaintext products, evaluated at its root as one multiply-accumulate.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct FusedSum {
    /// The `MulPlain` instructions (the tree's leaves), in plan order.
    pub leaves: Vec<usize>,
    /// The `Add` instructions, in plan order: the inner ones, then the root.
    pub adds: Vec<usize>,
}

impl FusedSum {
    pub fn root(&self) -> usize {
        self.adds.last().copied().unwrap_or(0)
    }

    /// Every instruction of the tree but the root, in plan order.
    pub fn members(&self) -> Vec<usize> {
        let mut m: Vec<usize> = self
            .leaves
            .iter()
            .chain(&self.adds[..self.adds.len().saturating_sub(1)])
            .copied()
            .collect();
        m.sort_unstable();
        m
    }
}

/// A ciphertext product, its relinearisation, optionally one addition, and the rescale of the result,
/// evaluated at the rescale as one key switch ending in a fused ModDown + rescale.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct FusedProduct {
    /// The `MulCt` instruction.
    pub mul: usize,
    /// The `Relinearize` of its tensor.
    pub relin: usize,
    /// The `Add` of the relinearised product and another value, if any.
    pub add: Option<usize>,
    /// The `Rescale` (the root).
    pub rescale: usize,
}

impl FusedProduct {
    /// Every instruction but the root, in plan order.
    pub fn members(&self) -> Vec<usize> {
        let mut m = vec![self.mul, self.relin];
        m.extend(self.add);
        m
    }
}

/// What fusion makes of an instruction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Role {
    /// Runs on its own.
    Alone,
    /// A product or inner addition of the fused sum with this index: a no-op, computed by the root.
    Member(usize),
    /// The root addition of the fused sum with this index: computes the whole tree.
    Root(usize),
    /// A product, relinearisation or addition of the fused product with this index: a no-op.
    ProductMember(usize),
    /// The rescale of the fused product with this index: computes it.
    ProductRoot(usize),
}

/// The fused sums of a plan, and every instruction's role.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Fusion {
    pub role: Vec<Role>,
    pub sums: Vec<FusedSum>,
    pub products: Vec<FusedProduct>,
}

impl Fusion {
    /// Nothing fused.
    pub fn none(plan: &Plan) -> Self {
        Self {
            role: vec![Role::Alone; plan.instrs.len()],
            sums: Vec::new(),
            products: Vec::new(),
        }
    }

    /// The maximal trees of single-reader additions over single-reader plaintext products, and (with
    /// `products`) the fused products.
    pub fn find(plan: &Plan, products: bool) -> Self {
        let mut fusion = Self::none(plan);
        // Readers of each value: operand slots, plan outputs and block markers.
        let mut readers: HashMap<CtId, usize> = HashMap::new();
        let mut defined: HashMap<CtId, usize> = HashMap::new();
        for ins in &plan.instrs {
            for v in ins.op.operands() {
                *readers.entry(v).or_default() += 1;
            }
            if defined.insert(ins.out, 0).is_some() {
                // Not single assignment: the executor runs such plans in order, unfused.
                return fusion;
            }
        }
        for sig in plan
            .outputs
            .iter()
            .chain(plan.blocks.iter().map(|b| &b.tensor))
        {
            for c in &sig.cts {
                *readers.entry(c.value).or_default() += 1;
            }
        }
        let single = |v: CtId| readers.get(&v).copied() == Some(1);
        // Trees still open to be merged into an addition above them, by their root's value.
        let mut open: HashMap<CtId, FusedSum> = HashMap::new();
        let mut done: Vec<FusedSum> = Vec::new();
        for (index, ins) in plan.instrs.iter().enumerate() {
            match ins.op {
                CtOp::MulPlain { .. } if single(ins.out) => {
                    open.insert(
                        ins.out,
                        FusedSum {
                            leaves: vec![index],
                            adds: Vec::new(),
                        },
                    );
                }
                CtOp::Add { a, b } if a != b && open.contains_key(&a) && open.contains_key(&b) => {
                    let (Some(ta), Some(tb)) = (open.remove(&a), open.remove(&b)) else {
                        continue;
                    };
                    let mut leaves = ta.leaves;
                    leaves.extend(tb.leaves);
                    leaves.sort_unstable();
                    let mut adds = ta.adds;
                    adds.extend(tb.adds);
                    adds.sort_unstable();
                    adds.push(index);
                    let tree = FusedSum { leaves, adds };
                    if single(ins.out) {
                        open.insert(ins.out, tree);
                    } else {
                        done.push(tree);
                    }
                }
                _ => {}
            }
        }
        // Open trees that no addition merged are rooted where they stand (a lone product stays alone).
        done.extend(open.into_values().filter(|t| !t.adds.is_empty()));
        done.sort_by_key(FusedSum::root);
        for (k, tree) in done.iter().enumerate() {
            for m in tree.members() {
                fusion.role[m] = Role::Member(k);
            }
            fusion.role[tree.root()] = Role::Root(k);
        }
        fusion.sums = done;
        if products {
            fusion.find_products(plan, &readers);
        }
        fusion
    }

    /// The chains MulCt -> Relinearize -> [Add] -> Rescale in which each value but the last has exactly
    /// one reader, the next instruction of the chain (instructions not already in a fused sum).
    fn find_products(&mut self, plan: &Plan, readers: &HashMap<CtId, usize>) {
        let single = |v: CtId| readers.get(&v).copied() == Some(1);
        // The one instruction reading each single-reader value.
        let mut reader_of: HashMap<CtId, usize> = HashMap::new();
        for (index, ins) in plan.instrs.iter().enumerate() {
            for v in ins.op.operands() {
                if single(v) {
                    reader_of.insert(v, index);
                }
            }
        }
        let next = |v: CtId| {
            if single(v) {
                reader_of.get(&v).copied()
            } else {
                None
            }
        };
        for (mul, ins) in plan.instrs.iter().enumerate() {
            if !matches!(ins.op, CtOp::MulCt { .. }) || self.role[mul] != Role::Alone {
                continue;
            }
            let Some(relin) = next(ins.out) else { continue };
            let r = &plan.instrs[relin];
            if !matches!(r.op, CtOp::Relinearize { x } if x == ins.out) {
                continue;
            }
            let Some(after) = next(r.out) else { continue };
            let (add, rescale) = match plan.instrs[after].op {
                CtOp::Rescale { .. } => (None, after),
                CtOp::Add { a, b } if a != b => {
                    let Some(s) = next(plan.instrs[after].out) else {
                        continue;
                    };
                    (Some(after), s)
                }
                _ => continue,
            };
            if !matches!(plan.instrs[rescale].op, CtOp::Rescale { .. }) {
                continue;
            }
            let chain = [Some(mul), Some(relin), add, Some(rescale)];
            if chain.iter().flatten().any(|&i| self.role[i] != Role::Alone) {
                continue;
            }
            let k = self.products.len();
            let p = FusedProduct {
                mul,
                relin,
                add,
                rescale,
            };
            for m in p.members() {
                self.role[m] = Role::ProductMember(k);
            }
            self.role[rescale] = Role::ProductRoot(k);
            self.products.push(p);
        }
    }

    /// A no-op of a fused sum or product (its root computes it).
    pub fn is_member(&self, index: usize) -> bool {
        matches!(
            self.role.get(index),
            Some(Role::Member(_) | Role::ProductMember(_))
        )
    }

    /// The root of the fused sum or product instruction `index` is a member of.
    pub fn root_of(&self, index: usize) -> Option<usize> {
        match self.role.get(index) {
            Some(Role::Member(k)) => self.sums.get(*k).map(FusedSum::root),
            Some(Role::ProductMember(k)) => self.products.get(*k).map(|p| p.rescale),
            _ => None,
        }
    }

    /// The fused product `index` is the root of.
    pub fn product_at(&self, index: usize) -> Option<&FusedProduct> {
        match self.role.get(index) {
            Some(Role::ProductRoot(k)) => self.products.get(*k),
            _ => None,
        }
    }

    /// The fused sum `index` is the root of.
    pub fn sum_at(&self, index: usize) -> Option<&FusedSum> {
        match self.role.get(index) {
            Some(Role::Root(k)) => self.sums.get(*k),
            _ => None,
        }
    }
}
