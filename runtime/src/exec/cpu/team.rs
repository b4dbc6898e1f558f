//! Two threads on one sample: the calling thread runs the flow and, for every large product, hands
//! half of the output columns to a helper thread (`Team::split`). This is what parallelises batch 1,
//! where the sample batch cannot be split: NinA-Transformer at batch 1 is bound by streaming its
//! weights (about 90 MB per call at the paper's size), and one core cannot saturate the memory system
//! (measured here: 6.5 GB/s from one core, 13.5 GB/s from two).
//!
//! The helper is a persistent thread owned by the executor (`Helper`): it spins between products
//! during a call and parks between calls, so a call pays neither a thread spawn nor a join. A helper
//! that has not picked a job up by the time the caller finished its own half (descheduled: a loaded
//! machine) has the job taken back by the caller, so a busy machine degrades to one thread instead
//! of waiting for the scheduler.
//!
//! In a browser build with shared memory (wasm32 with the `atomics` target feature: web/build.sh's
//! threads package) no thread can be spawned from Rust: a Web Worker that shares the module's memory
//! calls `serve_as_helper`, which puts the worker's thread in a pool and serves from it; a call takes
//! a helper from that pool and gives it back when done. The page's main thread never blocks
//! (browsers forbid `Atomics.wait` there): it only spins, in `split`, and takes a late job back.

use super::panels::{run_cols, RawGemm};
use std::cell::UnsafeCell;
use std::hint::spin_loop;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::{JoinHandle, Thread};

const IDLE: u8 = 0;
const ACTIVE: u8 = 1;
const SHUTDOWN: u8 = 2;

/// The hand-off between the calling thread and one helper.
pub(crate) struct Team {
    /// Sequence number of the last posted job (written by the caller only).
    posted: AtomicUsize,
    /// Sequence number of the last job taken (by the helper, or back by the caller).
    claimed: AtomicUsize,
    /// Sequence number of the last job the helper finished.
    done: AtomicUsize,
    /// IDLE (helper parks), ACTIVE (helper spins for jobs), SHUTDOWN (helper exits).
    state: AtomicU8,
    /// Written by the caller before posting job n, read by the helper only after claiming job n;
    /// the caller writes job n+1 only after job n was finished (by either thread).
    job: UnsafeCell<Option<(RawGemm, usize, usize)>>,
    fma: bool,
}

// SAFETY: `job` is accessed under the posted/claimed/done protocol above (Release/Acquire pairs order
// the accesses), never by both threads at once; the raw pointers it holds are used only while the
// caller that posted them waits in `split`.
unsafe impl Sync for Team {}
unsafe impl Send for Team {}

/// Spins before a waiting thread starts yielding its core.
const SPINS_BEFORE_YIELD: u32 = 1 << 14;

/// One wait step: spin for the first `SPINS_BEFORE_YIELD` steps, then yield the core.
fn back_off(spins: &mut u32) {
    *spins = spins.saturating_add(1);
    if *spins < SPINS_BEFORE_YIELD {
        spin_loop();
    } else {
        std::thread::yield_now();
    }
}

impl Team {
    fn new(fma: bool) -> Self {
        Team {
            posted: AtomicUsize::new(0),
            claimed: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            state: AtomicU8::new(IDLE),
            job: UnsafeCell::new(None),
            fma,
        }
    }

    /// The helper's loop: runs posted column ranges while ACTIVE, parks while IDLE.
    fn serve(&self) {
        let mut seen = self.posted.load(Ordering::Acquire);
        let mut spins = 0u32;
        loop {
            match self.state.load(Ordering::Acquire) {
                SHUTDOWN => return,
                IDLE => {
                    std::thread::park();
                    spins = 0;
                    continue;
                }
                _ => {}
            }
            let p = self.posted.load(Ordering::Acquire);
            if p == seen {
                back_off(&mut spins);
                continue;
            }
            seen = p;
            spins = 0;
            if self.take(p) {
                // SAFETY: we claimed job p, whose operands the caller wrote before posting it; the
                // caller does not touch `job` again before it sees `done` = p.
                if let Some((g, c0, c1)) = unsafe { *self.job.get() } {
                    // SAFETY: `split`'s contract: columns c0..c1 of `y` are ours until `done`.
                    unsafe { run(&g, c0, c1, self.fma) };
                }
                self.done.store(p, Ordering::Release);
                JOBS.fetch_add(1, Ordering::Relaxed);
            }
            // Else the caller took the job back (we were late) or a newer one is posted.
        }
    }

    /// Claims job `n` for whoever calls first (the helper or, when the helper is late, the caller).
    fn take(&self, n: usize) -> bool {
        self.claimed
            .compare_exchange(n - 1, n, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
    }

    /// Runs columns `mid..end` of `g` on the helper while `local` (columns `0..mid`) runs here;
    /// returns when both are done. If the helper has not picked the job up by the time `local` is
    /// done, this thread takes the job back and runs it itself; only a helper preempted in the
    /// middle of its half makes this thread wait (spinning, then yielding its core).
    ///
    /// # Safety
    /// `g`'s pointers are valid for columns `0..end`, and `local` touches only columns `0..mid` of
    /// `y`.
    pub unsafe fn split(&self, g: RawGemm, mid: usize, end: usize, local: impl FnOnce()) {
        *self.job.get() = Some((g, mid, end));
        let n = self.posted.load(Ordering::Relaxed) + 1;
        self.posted.store(n, Ordering::Release);
        local();
        if self.take(n) {
            run(&g, mid, end, self.fma);
            return;
        }
        let mut spins = 0u32;
        while self.done.load(Ordering::Acquire) != n {
            back_off(&mut spins);
        }
    }
}

/// The executor's helper thread.
pub(crate) struct Helper {
    team: Arc<Team>,
    thread: Thread,
    /// Native: the thread this helper spawned (joined on drop). None for a pooled Web Worker.
    #[cfg_attr(
        all(target_arch = "wasm32", target_feature = "atomics"),
        allow(dead_code)
    )]
    join: Option<JoinHandle<()>>,
}

impl Helper {
    /// Starts the helper (parked). `fma`: it runs the AVX2/FMA tiles (only when the CPU has them).
    /// None when the platform cannot start a thread (the caller then runs alone); in a browser
    /// build with shared memory, a helper from the pool of Web Workers (`serve_as_helper`), or None
    /// when none is free.
    pub fn spawn(fma: bool) -> Option<Self> {
        #[cfg(all(target_arch = "wasm32", target_feature = "atomics"))]
        {
            let _ = fma;
            pool::take()
        }
        #[cfg(not(all(target_arch = "wasm32", target_feature = "atomics")))]
        {
            let team = Arc::new(Team::new(fma));
            let t = team.clone();
            let join = std::thread::Builder::new()
                .name("nina-cpu-helper".into())
                .spawn(move || t.serve())
                .ok()?;
            Some(Helper {
                team,
                thread: join.thread().clone(),
                join: Some(join),
            })
        }
    }

    /// Wakes the helper for one call; it goes back to parking when the session is dropped (also
    /// when the call unwinds).
    pub fn session(&self) -> Session<'_> {
        self.team.state.store(ACTIVE, Ordering::Release);
        self.thread.unpark();
        Session(&self.team)
    }

    /// Whether a helper should stay with its executor between calls (native), or go back to the
    /// page's pool after each call (browser: any policy on the page may use it next).
    pub const KEPT: bool = cfg!(not(all(target_arch = "wasm32", target_feature = "atomics")));
}

impl Drop for Helper {
    fn drop(&mut self) {
        #[cfg(all(target_arch = "wasm32", target_feature = "atomics"))]
        pool::give_back(self.team.clone(), self.thread.clone());
        #[cfg(not(all(target_arch = "wasm32", target_feature = "atomics")))]
        {
            self.team.state.store(SHUTDOWN, Ordering::Release);
            self.thread.unpark();
            if let Some(t) = self.join.take() {
                let _ = t.join();
            }
        }
    }
}

/// Helpers a browser build with shared memory can use: Web Workers that called `serve_as_helper`.
#[cfg(all(target_arch = "wasm32", target_feature = "atomics"))]
mod pool {
    use super::{Arc, Helper, Team, Thread};
    use std::sync::{Mutex, TryLockError};

    static FREE: Mutex<Vec<(Arc<Team>, Thread)>> = Mutex::new(Vec::new());

    /// The pool under its lock, taken by spinning (a contended `lock` would wait with
    /// `Atomics.wait`, which traps on a page's main thread).
    fn with<R>(f: impl FnOnce(&mut Vec<(Arc<Team>, Thread)>) -> R) -> R {
        loop {
            match FREE.try_lock() {
                Ok(mut p) => return f(&mut p),
                Err(TryLockError::Poisoned(e)) => return f(&mut e.into_inner()),
                Err(TryLockError::WouldBlock) => std::hint::spin_loop(),
            }
        }
    }

    pub fn take() -> Option<Helper> {
        with(|p| p.pop()).map(|(team, thread)| Helper {
            team,
            thread,
            join: None,
        })
    }

    pub fn give_back(team: Arc<Team>, thread: Thread) {
        with(|p| p.push((team, thread)))
    }

    pub fn free() -> usize {
        with(|p| p.len())
    }
}

/// Serves as a helper of the CPU path from the calling thread, for ever: a browser build with
/// shared memory calls it from a Web Worker that shares the module's memory (the worker's event
/// loop is blocked from then on; it parks between calls). Elsewhere it returns at once: native
/// helpers are threads the executor starts itself.
pub fn serve_as_helper() {
    #[cfg(all(target_arch = "wasm32", target_feature = "atomics"))]
    {
        let team = Arc::new(Team::new(false));
        pool::give_back(team.clone(), std::thread::current());
        team.serve();
    }
}

/// Products' halves the helper threads of this process (or page) have run, over all executors: what
/// shows a helper really took part (a call run alone gives the same bits).
static JOBS: AtomicUsize = AtomicUsize::new(0);

/// `JOBS` (see there).
pub fn helper_jobs() -> usize {
    JOBS.load(Ordering::Relaxed)
}

/// Helpers free in the page's pool (browser build with shared memory); 0 elsewhere.
pub fn free_helpers() -> usize {
    #[cfg(all(target_arch = "wasm32", target_feature = "atomics"))]
    {
        pool::free()
    }
    #[cfg(not(all(target_arch = "wasm32", target_feature = "atomics")))]
    {
        0
    }
}

/// One call's use of the helper (see `Helper::session`).
pub(crate) struct Session<'a>(&'a Team);

impl Session<'_> {
    pub fn team(&self) -> &Team {
        self.0
    }
}

impl Drop for Session<'_> {
    fn drop(&mut self) {
        self.0.state.store(IDLE, Ordering::Release);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_fma(g: &RawGemm, c0: usize, c1: usize) {
    run_cols::<true>(g, c0, c1)
}

/// # Safety
/// As `run_cols`; `fma` only when the CPU has AVX2 and FMA.
unsafe fn run(g: &RawGemm, c0: usize, c1: usize, fma: bool) {
    #[cfg(target_arch = "x86_64")]
    if fma {
        return run_fma(g, c0, c1);
    }
    let _ = fma;
    run_cols::<false>(g, c0, c1)
}
