//! Keeps the model side alive: a panic while processing frames (a libtorch error, say) is
//! caught, reported at once (log at ERROR, `model_failure` counter, `/diagnostics` ERROR) and,
//! per `on_model_failure`, the weights are reloaded (the window restarts) or the caller is
//! told to stop the node.

use super::backend::{Backend, Processed};
use super::diagnostics::{Diagnostics, Reason};
use super::frontend::Prepared;
use super::params::ModelFailurePolicy;
use super::queue::process_batch;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Mutex;

/// The model failed and the policy says stop (or reloading failed too).
#[derive(Debug, thiserror::Error)]
#[error("model failed: {0}")]
pub struct ModelFailed(pub String);

/// Builds a fresh backend (reloads the weights).
pub type Reload = Box<dyn FnMut() -> anyhow::Result<Backend> + Send>;

/// A backend with its failure policy.
pub struct Supervisor {
    backend: Backend,
    policy: ModelFailurePolicy,
    reload: Reload,
    /// Backends rebuilt after a failure.
    pub restarts: u64,
}

impl Supervisor {
    pub fn new(backend: Backend, policy: ModelFailurePolicy, reload: Reload) -> Self {
        Supervisor {
            backend,
            policy,
            reload,
            restarts: 0,
        }
    }

    /// The current backend.
    pub fn backend(&mut self) -> &mut Backend {
        &mut self.backend
    }

    /// Runs a batch as [`process_batch`] does. A panic loses the batch; it is reported to
    /// `diag` and handled per the policy: `Ok` with no outputs after a restart, `Err` when the
    /// node must stop.
    pub fn run(
        &mut self,
        frames: Vec<Prepared>,
        diag: &Mutex<Diagnostics>,
    ) -> Result<Processed, ModelFailed> {
        let lock = || diag.lock().unwrap_or_else(|e| e.into_inner());
        let n = frames.len();
        let backend = &mut self.backend;
        let mut count = |r: Reason, d: String| lock().count(r, d);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            process_batch(backend, frames, &mut count)
        }));
        let why = match caught {
            Ok(done) => return Ok(done),
            Err(payload) => panic_text(payload.as_ref()),
        };
        let what = format!("model thread panicked ({why}); {n} frame(s) lost");
        match self.policy {
            ModelFailurePolicy::Exit => {
                lock().model_failed(format!("{what}; stopping (on_model_failure: exit)"));
                Err(ModelFailed(what))
            }
            ModelFailurePolicy::Restart => match (self.reload)() {
                Ok(mut fresh) => {
                    fresh.continue_sequences(&self.backend);
                    self.backend = fresh;
                    self.restarts += 1;
                    lock().model_failed(format!(
                        "{what}; model reloaded (restart {}), window restarts",
                        self.restarts
                    ));
                    Ok(Processed::default())
                }
                Err(e) => {
                    let what = format!("{what}; reloading the model failed: {e:#}");
                    lock().model_failed(what.clone());
                    Err(ModelFailed(what))
                }
            },
        }
    }
}

/// The message of a panic payload.
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".into()
    }
}
