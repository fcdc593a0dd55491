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
        for _ in 0..workers {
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
            });
        }
        drop(sender);
        for message in receiver {
            match message.and_then(|(i, result)| done(i, result)) {
                Ok(()) => {}
                Err(e) => {
                    // Stop handing out work; running episodes finish and are dropped.
                    next.store(usize::MAX / 2, Ordering::Relaxed);
                    return Err(e);
                }
            }
        }
        Ok(())
    })
}
