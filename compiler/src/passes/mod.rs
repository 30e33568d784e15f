//! One file per pass; see `crate::pass::all_passes` for the default order. `bootstrap_inputs` is a
//! step of `manage-scales`.

pub mod bootstrap_inputs;
pub mod calibrate;
pub mod collect_rotations;
pub mod fold_affine;
pub mod fold_batchnorm;
pub mod liveness;
pub mod lower;
pub mod manage_scales;
pub mod relinearize;
pub mod select_conv;
