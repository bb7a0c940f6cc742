//! Job kinds by name. Each stage of the method registers the kind that runs it
//! (`preprocess`, `pipeline`, …); the queue refuses to enqueue a kind nobody registered.

use std::collections::BTreeMap;
use std::sync::Arc;

use super::context::JobContext;

/// Why a handler stopped without a result; decides what the queue does next.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// A transient failure: run again with backoff, until `max_attempts`.
    #[error("retryable: {0}")]
    Retry(String),
    /// A permanent failure (bad parameters, missing data): fail now, no retry.
    #[error("aborted: {0}")]
    Abort(String),
    /// The handler saw its cancellation token and stopped.
    #[error("cancelled")]
    Cancelled,
}

/// The body of a job kind. It runs on a blocking thread (never on the async runtime), so it
/// may compute for minutes; it checks `ctx.is_cancelled()` between steps.
pub trait JobHandler: Send + Sync + 'static {
    fn run(&self, ctx: &JobContext) -> Result<serde_json::Value, JobError>;
}

impl<F> JobHandler for F
where
    F: Fn(&JobContext) -> Result<serde_json::Value, JobError> + Send + Sync + 'static,
{
    fn run(&self, ctx: &JobContext) -> Result<serde_json::Value, JobError> {
        self(ctx)
    }
}

/// A registered kind: its handler and its defaults.
#[derive(Clone)]
pub struct JobKind {
    pub name: String,
    pub handler: Arc<dyn JobHandler>,
    pub max_attempts: i64,
}

impl std::fmt::Debug for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JobKind")
            .field("name", &self.name)
            .field("max_attempts", &self.max_attempts)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Clone, Default)]
pub struct JobRegistry {
    kinds: BTreeMap<String, JobKind>,
}

impl JobRegistry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers (or replaces) `name` with up to 3 attempts.
    pub fn register(&mut self, name: &str, handler: impl JobHandler) -> &mut Self {
        self.register_with(name, 3, handler)
    }

    pub fn register_with(
        &mut self,
        name: &str,
        max_attempts: i64,
        handler: impl JobHandler,
    ) -> &mut Self {
        self.kinds.insert(
            name.to_string(),
            JobKind {
                name: name.to_string(),
                handler: Arc::new(handler),
                max_attempts: max_attempts.max(1),
            },
        );
        self
    }

    pub fn get(&self, name: &str) -> Option<&JobKind> {
        self.kinds.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.kinds.keys().map(String::as_str)
    }
}
