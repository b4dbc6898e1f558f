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

use super::panels::{run_cols, RawGemm};
use std::cell::UnsafeCell;
use std::hint::spin_loop;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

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
    thread: Option<JoinHandle<()>>,
}

impl Helper {
    /// Starts the helper (parked). `fma`: it runs the AVX2/FMA tiles (only when the CPU has them).
    /// None when the platform cannot start a thread (the caller then runs alone).
    pub fn spawn(fma: bool) -> Option<Self> {
        let team = Arc::new(Team::new(fma));
        let t = team.clone();
        let thread = std::thread::Builder::new()
            .name("nina-cpu-helper".into())
            .spawn(move || t.serve())
            .ok()?;
        Some(Helper {
            team,
            thread: Some(thread),
        })
    }

    /// Wakes the helper for one call; it goes back to parking when the session is dropped (also
    /// when the call unwinds).
    pub fn session(&self) -> Session<'_> {
        self.team.state.store(ACTIVE, Ordering::Release);
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
        Session(&self.team)
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        self.team.state.store(SHUTDOWN, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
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
