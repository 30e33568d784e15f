//! A small pool of large word buffers for the temporaries of key switching (digits, coefficient copies,
//! conversion outputs): at N = 2^16 one rotation needed ~150 MB of fresh allocations, and fresh pages cost
//! a page fault and kernel zeroing each (22 s of system time in one benchmark run). Buffers come back
//! with stale contents: `take` is only for buffers the caller overwrites entirely.

use std::sync::Mutex;

/// Buffers kept at most (a rotation at 2^16 holds 3 digits, 1 coefficient copy and 2 conversion outputs
/// at a time, per concurrent key switch).
const MAX_KEPT: usize = 12;

static POOL: Mutex<Vec<Vec<u64>>> = Mutex::new(Vec::new());

/// A buffer of exactly `len` words with unspecified contents (zeros if freshly allocated).
pub fn take(len: usize) -> Vec<u64> {
    let found = POOL.lock().ok().and_then(|mut pool| {
        // The smallest kept allocation that is large enough (growing a smaller one would copy it: a
        // fresh allocation is cheaper then).
        let best = pool
            .iter()
            .enumerate()
            .filter(|(_, v)| v.capacity() >= len)
            .min_by_key(|(_, v)| v.capacity())
            .map(|(i, _)| i)?;
        Some(pool.swap_remove(best))
    });
    match found {
        Some(mut v) => {
            // Within the capacity: no reallocation; only words beyond the old length are zeroed.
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
    if v.capacity() == 0 {
        return;
    }
    if let Ok(mut pool) = POOL.lock() {
        if pool.len() < MAX_KEPT {
            pool.push(v);
        } else if let Some(min) = pool
            .iter()
            .enumerate()
            .min_by_key(|(_, b)| b.capacity())
            .map(|(i, _)| i)
        {
            if pool[min].capacity() < v.capacity() {
                pool[min] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Buffers come back at exactly the asked length, smaller or larger than what was given back (the
    /// pool is shared with concurrently running tests, so only lengths are checked).
    #[test]
    fn take_gives_the_asked_length() {
        let mut v = take(1000);
        assert_eq!(v.len(), 1000);
        v.iter_mut().for_each(|x| *x = 7);
        give(v);
        assert_eq!(take(10).len(), 10);
        let w = take(500);
        assert_eq!(w.len(), 500);
        give(w);
        assert_eq!(take(900).len(), 900);
        assert_eq!(take(5000).len(), 5000);
    }
}
