//! What a worker runs on a pair: the [`Backend`] seam between the service and the engine.
//! The server runs the loaded [`Model`] itself; the seam exists so a different forward (a
//! wrapper that injects a fault, in the fault-isolation tests) can be put behind the same
//! queue, workers and transport without touching them.

use crate::engine::{EngineError, ImageInput, MatchOptions, MatchOutput, Model, Workspace};

/// One pair forward, called on a worker thread inside that worker's rayon pool.
pub trait Backend: Send + Sync + 'static {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
    ) -> Result<MatchOutput, EngineError>;
}

impl Backend for Model {
    fn forward(
        &self,
        ws: &mut Workspace,
        a: &ImageInput,
        b: &ImageInput,
        opts: &MatchOptions,
    ) -> Result<MatchOutput, EngineError> {
        Model::forward(self, ws, a, b, opts)
    }
}
