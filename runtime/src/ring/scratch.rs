//! A pool of large word buffers for the temporaries of key switching (digits, coefficient copies,
//! conversion outputs): at N = 2^16 one rotation needed ~150 MB of fresh allocations, and fresh pages cost
//! a page fault and kernel zeroing each (22 s of system time in one benchmark run). Buffers come back
//! with stale contents: `take` is only for buffers the caller overwrites entirely.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Words kept at most, summed over the kept buffers (an upper bound on what the pool holds beyond the
/// live polynomials). Until session 6 the pool kept 12 buffers: a bootstrap at N = 2^16 has far more
/// buffers in flight (the 8 hoisted babies of a transform alone are 16 polynomials of 14 MiB), so most of
/// them went back to the allocator, which purges freed memory after a delay, and the next operation paid
/// page faults and zeroing again (10.9% of a one-thread bootstrap's samples in `clear_page_erms`).
/// 96 Mi words = 768 MiB: a bootstrap's working set at 2^16 (0.6-0.65 GiB) fits.
const MAX_KEPT_WORDS: usize = 96 << 20;

/// The bound in force (words): `MAX_KEPT_WORDS` unless a caller set another with
/// [`set_max_kept_bytes`].
static MAX_KEPT: AtomicUsize = AtomicUsize::new(MAX_KEPT_WORDS);

fn max_kept_words() -> usize {
    MAX_KEPT.load(Ordering::Relaxed)
}

/// Sets the most bytes the pool keeps (rounded down to words; `None`: the default, 768 MiB) and
/// frees, before returning, the kept buffers beyond the new bound (smallest first). Returns the bound
/// in force before, in bytes. Why a caller sets it: the pool is sized for a bootstrap's working set;
/// a plan executor between bootstraps holds keys and ciphertexts instead, and buffers idle in the
/// pool there count in its peak. Results never depend on the bound (pooled buffers are overwritten).
pub fn set_max_kept_bytes(bytes: Option<usize>) -> usize {
    let words = bytes.map_or(MAX_KEPT_WORDS, |b| b / 8);
    let before = MAX_KEPT.swap(words, Ordering::Relaxed);
    let freed = POOL.lock().map(|mut pool| pool.make_room(0, words));
    drop(freed);
    before * 8
}

/// Bytes of the buffers the pool keeps now (their capacities).
pub fn kept_bytes() -> usize {
    POOL.lock().map_or(0, |pool| pool.words * 8)
}

struct Pool {
    buffers: Vec<Vec<u64>>,
    /// Sum of the kept buffers' capacities.
    words: usize,
}

static POOL: Mutex<Pool> = Mutex::new(Pool {
    buffers: Vec::new(),
    words: 0,
});

impl Pool {
    /// Removes the smallest kept buffers until `extra` more words fit the budget `max_words`, and returns
    /// them (the caller frees them after releasing the lock, so that no thread waits on another's free).
    #[must_use]
    fn make_room(&mut self, extra: usize, max_words: usize) -> Vec<Vec<u64>> {
        let mut removed = Vec::new();
        while self.words + extra > max_words {
            let Some(min) = self
                .buffers
                .iter()
                .enumerate()
                .min_by_key(|(_, b)| b.capacity())
                .map(|(i, _)| i)
            else {
                break;
            };
            let dropped = self.buffers.swap_remove(min);
            self.words -= dropped.capacity();
            removed.push(dropped);
        }
        removed
    }

    /// The smallest kept buffer of at least `len` words (Ok); on a miss (Err), the kept buffers (too
    /// small for this request) that the fresh allocation would take beyond the budget, for the caller
    /// to free.
    fn take(&mut self, len: usize, max_words: usize) -> Result<Vec<u64>, Vec<Vec<u64>>> {
        // The smallest kept allocation that is large enough (growing a smaller one would copy it: a
        // fresh allocation is cheaper then).
        let best = self
            .buffers
            .iter()
            .enumerate()
            .filter(|(_, v)| v.capacity() >= len)
            .min_by_key(|(_, v)| v.capacity())
            .map(|(i, _)| i);
        match best {
            Some(i) => {
                let v = self.buffers.swap_remove(i);
                self.words -= v.capacity();
                Ok(v)
            }
            None => Err(self.make_room(len, max_words)),
        }
    }

    /// Keeps `v`, then removes the smallest kept buffers while over the budget and returns them (or `v`
    /// itself when it exceeds the budget alone) for the caller to free.
    #[must_use]
    fn give(&mut self, v: Vec<u64>, max_words: usize) -> Vec<Vec<u64>> {
        let words = v.capacity();
        if words == 0 || words > max_words {
            return vec![v];
        }
        self.words += words;
        self.buffers.push(v);
        self.make_room(0, max_words)
    }
}

/// A buffer of exactly `len` words with unspecified contents (zeros if freshly allocated).
pub fn take(len: usize) -> Vec<u64> {
    // The guard drops when the closure returns: buffers to free are freed after the lock is released.
    let found = POOL.lock().map(|mut pool| pool.take(len, max_kept_words()));
    match found {
        Ok(Ok(mut v)) => {
            // Within the capacity: no reallocation; only words beyond the old length are zeroed.
            if v.len() >= len {
                v.truncate(len);
            } else {
                v.resize(len, 0);
            }
            v
        }
        Ok(Err(freed)) => {
            drop(freed);
            vec![0; len]
        }
        Err(_) => vec![0; len],
    }
}

/// Returns a buffer to the pool (the smallest kept ones are dropped while the pool is over its budget).
pub fn give(v: Vec<u64>) {
    let freed = POOL.lock().map(|mut pool| pool.give(v, max_kept_words()));
    drop(freed);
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

    /// The pool keeps at most its budget in words, drops the smallest buffers first, serves a request
    /// from the smallest buffer that is large enough, and on a miss makes room for the fresh allocation.
    #[test]
    fn pool_keeps_its_word_budget() {
        let budget = 1000;
        let mut pool = Pool {
            buffers: Vec::new(),
            words: 0,
        };
        for len in [100, 400, 200, 300] {
            assert!(pool.give(Vec::with_capacity(len), budget).is_empty());
        }
        assert_eq!(pool.words, 1000);
        // A fifth buffer pushes the smallest (100) and then the next smallest (200) out.
        let freed: Vec<usize> = pool
            .give(Vec::with_capacity(250), budget)
            .iter()
            .map(Vec::capacity)
            .collect();
        assert_eq!(freed, vec![100, 200]);
        let mut kept: Vec<usize> = pool.buffers.iter().map(Vec::capacity).collect();
        kept.sort_unstable();
        assert_eq!(kept, vec![250, 300, 400]);
        assert_eq!(pool.words, 950);
        // The smallest buffer that is large enough serves a request.
        assert_eq!(pool.take(260, budget).map(|v| v.capacity()), Ok(300));
        assert_eq!(pool.words, 650);
        // A miss (nothing of 700 words) drops buffers until 700 more words fit: 650 + 700 > 1000, so
        // the 250 goes first, then the 400.
        let freed = pool.take(700, budget).unwrap_err();
        assert_eq!(freed.len(), 2);
        assert_eq!(pool.words, 0);
        // A buffer beyond the budget is not kept at all.
        assert_eq!(pool.give(Vec::with_capacity(2000), budget).len(), 1);
        assert_eq!(pool.words, 0);
    }
}
