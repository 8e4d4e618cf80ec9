//! Order-preserving parallel map over a slice, for reading and writing many
//! episode files at once.

/// The number of threads to use: `jobs` if given, else every core.
pub fn jobs_or_all_cores(jobs: Option<usize>) -> usize {
    jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    })
    .max(1)
}

/// Maps `f` over `items` on a rayon pool of `jobs` threads, keeping the
/// input order. Items are handed out one at a time, so slow items (a long
/// episode, a deep lookahead) do not hold up a thread's share; the result
/// does not depend on `jobs`.
pub fn map<T: Sync, R: Send>(items: &[T], jobs: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    use rayon::prelude::*;
    let jobs = jobs.max(1).min(items.len().max(1));
    if jobs == 1 {
        return items.iter().map(f).collect();
    }
    match rayon::ThreadPoolBuilder::new().num_threads(jobs).build() {
        Ok(pool) => pool.install(|| items.par_iter().with_max_len(1).map(&f).collect()),
        // No threads to be had: the same work, in order, on this one.
        Err(_) => items.iter().map(f).collect(),
    }
}

/// [`map`] on every core.
pub fn map_all_cores<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    map(items, jobs_or_all_cores(None), f)
}
