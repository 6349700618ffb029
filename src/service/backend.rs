//! What a worker runs on a pair: the [`Backend`] seam between the service and the engine.
//! The server runs the loaded [`Model`] itself; the seam exists so a different forward (a
//! wrapper that injects a fault, in the fault-isolation tests) can be put behind the same
//! queue, workers and transport without touching them.

use crate::engine::{
    EngineError, ImageInput, Interrupt, MatchOptions, MatchOutput, Model, Workspace,
};

/// One pair forward, called on a worker thread inside that worker's rayon pool. It returns
/// [`EngineError::Interrupted`] soon after `stop` fires.
pub trait Backend: Send + Sync + 'static {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError>;
}

impl Backend for Model {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
        stop: &dyn Interrupt,
    ) -> Result<MatchOutput, EngineError> {
        Model::forward_interruptible(self, ws, a, b, opts, stop)
    }
}
