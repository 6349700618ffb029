//! Cooperative interruption of a forward. The caller's predicate is polled between stages, once
//! per attention query block and once per Sinkhorn iteration, so a forward whose answer nobody
//! waits for any more (deadline passed, client gone, server shutting down) gives its threads
//! back within one such unit of work, whatever the keypoint count or iteration budget.

/// Asks a running forward to stop. Called from the engine's threads, often: keep it cheap (an
/// atomic load, a clock read). Any `Fn() -> bool + Sync` closure is one.
pub trait Interrupt: Sync {
    fn interrupted(&self) -> bool;
}

impl<F: Fn() -> bool + Sync> Interrupt for F {
    fn interrupted(&self) -> bool {
        self()
    }
}

/// Never interrupts: the plain [`crate::engine::Model::forward`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Never;

impl Interrupt for Never {
    fn interrupted(&self) -> bool {
        false
    }
}
