//! The thread pool that steps environments: runs one closure over a batch of jobs on a fixed number of
//! threads and returns when all are done. Jobs are split into contiguous blocks, one per thread; which
//! thread runs a job never affects its result (each job owns its environment). Owns no RL logic.
//!
//! Built on a persistent rayon pool of `threads − 1` workers; the caller runs the first block itself.
//! Measured on the 2-core development machine (hopper, 2 envs, shared with other builds): spawning scoped
//! threads per step (`std::thread::scope`) ran at 0.24–0.44× one thread, because every env step paid for
//! two thread creations; the persistent pool ran at 0.9–1.04× under the same load (see the README of the
//! issue-3 report for the quiet-machine numbers).

/// A fixed number of threads for batches of independent jobs.
#[derive(Debug)]
pub struct WorkerPool {
    threads: usize,
    /// `threads − 1` workers; `None` when everything runs on the caller's thread.
    pool: Option<rayon::ThreadPool>,
}

impl WorkerPool {
    /// A pool of `threads` threads counting the caller (at least 1; 1 runs every job on the caller's
    /// thread and starts no worker).
    pub fn new(threads: usize) -> WorkerPool {
        let threads = threads.max(1);
        let pool = (threads > 1).then(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads - 1)
                .thread_name(|i| format!("relce-env-{i}"))
                .build()
                .expect("should start the environment worker threads")
        });
        WorkerPool { threads, pool }
    }

    /// Number of threads, counting the caller.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f` on every job and waits for all of them. Job `k` of `n` runs in block `k * t / n`; block 0
    /// runs on the caller's thread.
    pub fn run<T: Send>(&self, jobs: Vec<T>, f: impl Fn(T) + Sync) {
        let n = jobs.len();
        let t = self.threads.min(n);
        let Some(pool) = self.pool.as_ref().filter(|_| t > 1) else {
            jobs.into_iter().for_each(f);
            return;
        };
        let mut blocks: Vec<Vec<T>> = (0..t).map(|_| Vec::with_capacity(n.div_ceil(t))).collect();
        for (k, job) in jobs.into_iter().enumerate() {
            blocks[k * t / n].push(job);
        }
        let f = &f;
        let mut blocks = blocks.into_iter();
        let mine = blocks.next().expect("should have at least one block");
        pool.in_place_scope(|scope| {
            for block in blocks {
                scope.spawn(move |_| block.into_iter().for_each(f));
            }
            mine.into_iter().for_each(f);
        });
    }
}
