//! The server's lifecycle, owned in one place: starting (workers warming up), serving, a failed
//! warm-up, draining. Admission, the handlers, open streams and the server control all read it
//! here; every change is published on a watch channel so waiters (open streams, `wait_ready`)
//! wake up.

use tokio::sync::watch;

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Listening, NOT_SERVING: the workers are warming up. Requests get UNAVAILABLE.
    Starting,
    /// SERVING: requests are admitted.
    Serving,
    /// The warm-up failed; the server stays NOT_SERVING.
    Failed(String),
    /// Shutting down: nothing new is admitted, open streams end after their in-flight requests.
    Draining,
}

#[derive(Debug)]
pub struct Lifecycle {
    tx: watch::Sender<Phase>,
}

impl Default for Lifecycle {
    fn default() -> Self {
        Lifecycle {
            tx: watch::Sender::new(Phase::Starting),
        }
    }
}

impl Lifecycle {
    pub fn phase(&self) -> Phase {
        self.tx.borrow().clone()
    }

    pub fn is_draining(&self) -> bool {
        *self.tx.borrow() == Phase::Draining
    }

    /// Starting -> Serving; false (and no change) in any other phase, e.g. a drain that began
    /// during the warm-up.
    pub fn serve(&self) -> bool {
        self.tx.send_if_modified(|p| {
            let starting = *p == Phase::Starting;
            if starting {
                *p = Phase::Serving;
            }
            starting
        })
    }

    /// Starting -> Failed(why).
    pub fn fail(&self, why: String) {
        self.tx.send_if_modified(|p| {
            let starting = *p == Phase::Starting;
            if starting {
                *p = Phase::Failed(why);
            }
            starting
        });
    }

    /// Any phase -> Draining, for good; true the first time.
    pub fn drain(&self) -> bool {
        self.tx.send_if_modified(|p| {
            let first = *p != Phase::Draining;
            *p = Phase::Draining;
            first
        })
    }

    /// A receiver that sees every later change.
    pub fn watch(&self) -> watch::Receiver<Phase> {
        self.tx.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_move_one_way() {
        let l = Lifecycle::default();
        assert_eq!(l.phase(), Phase::Starting);
        assert!(l.serve() && l.phase() == Phase::Serving);
        assert!(!l.serve());
        l.fail("late".into());
        assert_eq!(l.phase(), Phase::Serving);
        assert!(l.drain() && l.is_draining() && !l.drain());
        assert!(!l.serve());
        let early = Lifecycle::default();
        assert!(early.drain());
        assert!(!early.serve(), "a drain during the warm-up is final");
        let failed = Lifecycle::default();
        failed.fail("no pool".into());
        assert_eq!(failed.phase(), Phase::Failed("no pool".into()));
        assert!(!failed.serve());
    }
}
