//! Fault injection for tests and demonstrations.

use magservo_core::{Frame, FrameSource, SourceError};

/// A frame source that fails (as an unplugged camera would) after `frames` frames.
#[derive(Debug)]
pub struct CutAfter<S> {
    inner: S,
    remaining: u64,
}

impl<S: FrameSource> CutAfter<S> {
    /// Wrap `inner`; frame number `frames` (0-based) and later fail.
    pub fn new(inner: S, frames: u64) -> Self {
        Self {
            inner,
            remaining: frames,
        }
    }
}

impl<S: FrameSource> FrameSource for CutAfter<S> {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.remaining == 0 {
            return Err(SourceError::Failed(
                "frame source cut (fault injection)".into(),
            ));
        }
        self.remaining -= 1;
        self.inner.next_frame()
    }
}
