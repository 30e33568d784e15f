//! A small pool of large word buffers for the temporaries of key switching (digits, coefficient copies,
//! conversion outputs): at N = 2^16 one rotation needed ~150 MB of fresh allocations, and fresh pages cost
//! a page fault and kernel zeroing each (22 s of system time in one benchmark run). Buffers come back
//! with stale contents: `take` is only for buffers the caller overwrites entirely.

use std::sync::Mutex;

/// Buffers kept at most (a rotation at 2^16 holds 3 digits, 1 coefficient copy and 2 conversion outputs
/// at a time, per concurrent key switch).
const MAX_KEPT: usize = 12;

static POOL: Mutex<Vec<Vec<u64>>> = Mutex::new(Vec::new());

/// A buffer of exactly `len` words with unspecified contents (zeros where it had to grow).
pub fn take(len: usize) -> Vec<u64> {
    let found = POOL.lock().ok().and_then(|mut pool| {
        // The smallest kept buffer that is long enough: no zeroing, least waste.
        let best = pool
            .iter()
            .enumerate()
            .filter(|(_, v)| v.len() >= len)
            .min_by_key(|(_, v)| v.len())
            .map(|(i, _)| i)
            .or_else(|| {
                // Else the longest one, grown (zeroes only the new part).
                pool.iter()
                    .enumerate()
                    .max_by_key(|(_, v)| v.len())
                    .map(|(i, _)| i)
            })?;
        Some(pool.swap_remove(best))
    });
    match found {
        Some(mut v) => {
            if v.len() >= len {
                v.truncate(len);
            } else {
                v.resize(len, 0);
            }
            v
        }
        None => vec![0; len],
    }
}

/// Returns a buffer to the pool (the smallest kept one is dropped if the pool is full).
pub fn give(v: Vec<u64>) {
    if v.is_empty() {
        return;
    }
    if let Ok(mut pool) = POOL.lock() {
        if pool.len() < MAX_KEPT {
            pool.push(v);
        } else if let Some(min) = pool
            .iter()
            .enumerate()
            .min_by_key(|(_, b)| b.len())
            .map(|(i, _)| i)
        {
            if pool[min].len() < v.len() {
                pool[min] = v;
            }
        }
    }
}
