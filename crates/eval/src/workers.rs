//! Episodes in parallel: one simulator (with its renderer, which holds an EGL context and
//! stays on its thread) per worker thread, results handed back to the caller's thread.

use crate::error::Result;
use crate::sim::Sim;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

/// Runs `job(sim, worker_state, i)` for `i` in `jobs` on `workers` threads, each with the
/// simulator and state `init` makes, and calls `done(i, result)` on this thread as results
/// arrive (in completion order). An `init` failure ends the run with that error.
pub fn run<S, T, I, J, D>(jobs: &[usize], workers: usize, init: I, job: J, mut done: D) -> Result<()>
where
    T: Send,
    I: Fn() -> Result<(Sim, S)> + Sync,
    J: Fn(&mut Sim, &mut S, usize) -> T + Sync,
    D: FnMut(usize, T) -> Result<()>,
{
    let next = AtomicUsize::new(0);
    let workers = workers.clamp(1, jobs.len().max(1));
    std::thread::scope(|scope| {
        let (sender, receiver) = mpsc::channel::<Result<(usize, T)>>();
        let threads: Vec<_> = (0..workers)
            .map(|_| {
                let sender = sender.clone();
                let (next, init, job) = (&next, &init, &job);
                scope.spawn(move || {
                    let (mut sim, mut state) = match init() {
                        Ok(made) => made,
                        Err(e) => {
                            let _ = sender.send(Err(e));
                            return;
                        }
                    };
                    loop {
                        let n = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&i) = jobs.get(n) else { break };
                        if sender.send(Ok((i, job(&mut sim, &mut state, i)))).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        drop(sender);
        let mut outcome = Ok(());
        for message in receiver {
            if let Err(e) = message.and_then(|(i, result)| done(i, result)) {
                // Stop handing out work; running episodes finish and are dropped.
                next.store(usize::MAX / 2, Ordering::Relaxed);
                outcome = Err(e);
                break;
            }
        }
        // The scope alone waits for each worker's closure, not for its thread: the thread's
        // local destructors (EGL's and glvnd's per-thread state among them) could still be
        // running while this process went on to exit, which sometimes aborted with glibc's
        // "double free or corruption" and stopped once the threads were joined.
        for thread in threads {
            if let Err(panic) = thread.join() {
                std::panic::resume_unwind(panic);
            }
        }
        outcome
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool;
    use std::time::Duration;

    static THREAD_STATE_FREED: AtomicBool = AtomicBool::new(false);

    /// Per-thread state with a slow destructor, as a GL driver's is.
    struct SlowThreadState;

    impl Drop for SlowThreadState {
        fn drop(&mut self) {
            std::thread::sleep(Duration::from_millis(200));
            THREAD_STATE_FREED.store(true, Ordering::SeqCst);
        }
    }

    thread_local! {
        static STATE: SlowThreadState = const { SlowThreadState };
    }

    #[test]
    fn a_run_returns_after_its_threads_have_ended_not_only_their_work() {
        let mut results = Vec::new();
        run(
            &[0, 1],
            1,
            || {
                STATE.with(|_| {});
                Ok((Sim::new(16, false)?, ()))
            },
            |_, _, i| i,
            |_, i| {
                results.push(i);
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(results, [0, 1]);
        assert!(
            THREAD_STATE_FREED.load(Ordering::SeqCst),
            "the worker's thread-local destructors were still running when the run returned"
        );
    }
}
