//! The thread pool that steps environments: runs one closure over a batch of jobs on a fixed number of
//! threads and returns when all are done. Jobs are split into contiguous blocks, one per thread; which
//! thread runs a job never affects its result (each job owns its environment). Owns no RL logic.

/// A fixed number of threads for batches of independent jobs.
#[derive(Debug)]
pub struct WorkerPool {
    threads: usize,
}

impl WorkerPool {
    /// A pool of `threads` threads (at least 1; 1 runs every job on the caller's thread).
    pub fn new(threads: usize) -> WorkerPool {
        WorkerPool {
            threads: threads.max(1),
        }
    }

    /// Number of threads.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f` on every job and waits for all of them. Job `k` of `n` runs in block `k * t / n`.
    pub fn run<T: Send>(&self, jobs: Vec<T>, f: impl Fn(T) + Sync) {
        let n = jobs.len();
        let t = self.threads.min(n);
        if t <= 1 {
            jobs.into_iter().for_each(f);
            return;
        }
        let mut blocks: Vec<Vec<T>> = (0..t).map(|_| Vec::with_capacity(n.div_ceil(t))).collect();
        for (k, job) in jobs.into_iter().enumerate() {
            blocks[k * t / n].push(job);
        }
        let f = &f;
        std::thread::scope(|scope| {
            let mut blocks = blocks.into_iter();
            let mine = blocks.next().expect("should have at least one block");
            for block in blocks {
                scope.spawn(move || block.into_iter().for_each(f));
            }
            mine.into_iter().for_each(f);
        });
    }
}
