//! The thread pool that steps environments: persistent worker threads that, together with the caller,
//! run a batch of independent jobs and hand them back when all are done. Owns no RL logic.
//!
//! Jobs are owned values (an environment with its action and output buffers) moved into the batch and
//! back out, so workers never borrow the caller's data and no `unsafe` is needed. Job `k` of `n` belongs
//! to thread `k * threads / n` (the caller is thread 0), so in steady state an environment stays on one
//! core with its MuJoCo data in that core's cache. A thread that has run its own jobs then runs any job
//! nobody has claimed yet: a worker that wakes late, or is descheduled on a busy machine, never holds the
//! batch up. Which thread runs a job never affects its result (each job owns its environment), so results
//! are identical whatever the thread count.
//!
//! Why not simpler (measured with `bench env --task hopper --envs 2` on the shared 2-core development
//! machine while other builds ran): spawning scoped threads per step (`std::thread::scope`) ran at
//! 0.24-0.44x one thread, since every env step paid for thread creation; a rayon pool whose workers had
//! to run their share (`in_place_scope`) ran at 0.72-1.05x, waiting for descheduled workers. Idle threads
//! poll briefly with `yield_now` (cheap when the machine is idle, and gives the core away when it is not)
//! before sleeping.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle thread polls for new work before it sleeps on a condition variable: a few hopper
/// steps, so back-to-back batches do not pay for a wake-up, short enough not to steal much CPU from a
/// learner that runs between batches.
const SPIN: Duration = Duration::from_micros(200);

/// A batch of jobs being run.
struct Batch<J> {
    jobs: Vec<Mutex<Option<J>>>,
    work: fn(&mut J),
    /// One flag per job: set by the thread that runs it.
    claimed: Vec<AtomicBool>,
    /// Threads the jobs are split over (blocks of `k * threads / n`).
    threads: usize,
    done: AtomicUsize,
    /// A job panicked (a broken invariant); the caller re-raises it once the batch is over.
    panicked: AtomicBool,
    finished: Mutex<bool>,
    finished_cv: Condvar,
}

impl<J> Batch<J> {
    /// Runs the jobs of thread `me`'s own block, then any job nobody has claimed yet.
    fn help(&self, me: usize) {
        let n = self.jobs.len();
        let own = (0..n).filter(|k| k * self.threads / n == me);
        for i in own.chain(0..n) {
            if self.claimed[i].swap(true, Ordering::AcqRel) {
                continue;
            }
            {
                let mut slot = self.jobs[i].lock().expect("should lock a job slot");
                if let Some(job) = slot.as_mut() {
                    let work = self.work;
                    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(job))).is_err() {
                        self.panicked.store(true, Ordering::Release);
                    }
                }
            }
            if self.done.fetch_add(1, Ordering::AcqRel) + 1 == n {
                *self.finished.lock().expect("should lock the batch") = true;
                self.finished_cv.notify_all();
            }
        }
    }
}

/// What workers wait on.
struct Shared<J> {
    state: Mutex<State<J>>,
    wake: Condvar,
    /// Bumped for every batch (and on shutdown), polled while spinning.
    generation: AtomicU64,
}

struct State<J> {
    batch: Option<Arc<Batch<J>>>,
    shutdown: bool,
}

/// A fixed number of threads, counting the caller, for batches of independent jobs of type `J`.
pub struct WorkerPool<J: Send + 'static> {
    threads: usize,
    shared: Arc<Shared<J>>,
    workers: Vec<JoinHandle<()>>,
}

impl<J: Send + 'static> std::fmt::Debug for WorkerPool<J> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool").field("threads", &self.threads).finish()
    }
}

impl<J: Send + 'static> WorkerPool<J> {
    /// A pool of `threads` threads counting the caller (at least 1; 1 runs every job on the caller's
    /// thread and starts no worker).
    pub fn new(threads: usize) -> WorkerPool<J> {
        let threads = threads.max(1);
        let shared = Arc::new(Shared {
            state: Mutex::new(State { batch: None, shutdown: false }),
            wake: Condvar::new(),
            generation: AtomicU64::new(0),
        });
        let workers = (1..threads)
            .map(|i| {
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("relce-env-{i}"))
                    .spawn(move || worker(&shared, i))
                    .expect("should start an environment worker thread")
            })
            .collect();
        WorkerPool { threads, shared, workers }
    }

    /// Number of threads, counting the caller.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `work` on every job and returns the jobs in their order once all are done.
    pub fn run(&self, jobs: Vec<J>, work: fn(&mut J)) -> Vec<J> {
        if self.workers.is_empty() || jobs.len() <= 1 {
            let mut jobs = jobs;
            jobs.iter_mut().for_each(work);
            return jobs;
        }
        let n = jobs.len();
        let batch = Arc::new(Batch {
            jobs: jobs.into_iter().map(|j| Mutex::new(Some(j))).collect(),
            work,
            claimed: (0..n).map(|_| AtomicBool::new(false)).collect(),
            threads: self.threads,
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            finished: Mutex::new(false),
            finished_cv: Condvar::new(),
        });
        {
            let mut state = self.shared.state.lock().expect("should lock the pool");
            state.batch = Some(Arc::clone(&batch));
            self.shared.generation.fetch_add(1, Ordering::AcqRel);
        }
        self.shared.wake.notify_all();
        batch.help(0);
        let start = Instant::now();
        while batch.done.load(Ordering::Acquire) < n && start.elapsed() < SPIN {
            std::thread::yield_now();
        }
        let mut finished = batch.finished.lock().expect("should lock the batch");
        while !*finished {
            finished = batch.finished_cv.wait(finished).expect("should wait for the batch");
        }
        drop(finished);
        self.shared.state.lock().expect("should lock the pool").batch = None;
        assert!(!batch.panicked.load(Ordering::Acquire), "an environment job panicked (see the message above)");
        batch
            .jobs
            .iter()
            .map(|slot| slot.lock().expect("should lock a job slot").take().expect("should hold every job"))
            .collect()
    }
}

impl<J: Send + 'static> Drop for WorkerPool<J> {
    fn drop(&mut self) {
        self.shared.state.lock().map(|mut s| s.shutdown = true).ok();
        self.shared.generation.fetch_add(1, Ordering::AcqRel);
        self.shared.wake.notify_all();
        for worker in self.workers.drain(..) {
            let _ = worker.join();
        }
    }
}

/// A worker: waits for a batch (polling briefly, then sleeping), helps run it, repeats until shutdown.
fn worker<J>(shared: &Shared<J>, me: usize) {
    let mut seen = 0;
    loop {
        let start = Instant::now();
        while shared.generation.load(Ordering::Acquire) == seen && start.elapsed() < SPIN {
            std::thread::yield_now();
        }
        let batch = {
            let mut state = shared.state.lock().expect("should lock the pool");
            while shared.generation.load(Ordering::Acquire) == seen && !state.shutdown {
                state = shared.wake.wait(state).expect("should wait for work");
            }
            if state.shutdown {
                return;
            }
            seen = shared.generation.load(Ordering::Acquire);
            state.batch.clone()
        };
        if let Some(batch) = batch {
            batch.help(me);
        }
    }
}
