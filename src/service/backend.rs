//! What a worker runs on a pair: the [`Backend`] seam between the service and the engine.
//! The server runs the loaded [`Model`] itself; the seam exists so a different forward (a
//! wrapper that injects a fault, in the fault-isolation tests) can be put behind the same
//! queue, workers and transport without touching them.

use crate::engine::{
    EngineError, ImageInput, Interrupt, MatchOptions, MatchOutput, Model, SinkhornKind, Workspace,
};

/// One pair forward, called on a worker thread inside that worker's rayon pool. It returns
/// [`EngineError::Interrupted`] soon after `stop` fires. The inputs are a
/// [`DecodedRequest`](super::decode::DecodedRequest)'s, which only `decode` constructs, after
/// checking them against the model: a request is validated once, there.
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
        // Validated when decoded (see the trait); the engine's checked entry is for library users.
        self.forward_unchecked(ws, a, b, opts, SinkhornKind::Scaling, stop)
    }
}
