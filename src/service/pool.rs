//! A bounded pool for CPU work (filter updates, rollouts), off the async reactor.
//!
//! At most `workers` jobs run at once, each on a tokio blocking thread, and at
//! most `max_queue` wait for a slot; a job beyond that is refused at once with
//! RESOURCE_EXHAUSTED instead of queueing without bound. The reactor threads only
//! await, so health checks, metrics and other scenes' I/O stay responsive while
//! every worker is busy. A job that is already running finishes even if its caller
//! goes away (a client vanishing mid-stream cannot leave a filter half updated).

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use tokio::sync::Semaphore;

use super::error::ServiceError;

/// The pool (cheap to clone).
#[derive(Debug, Clone)]
pub struct WorkerPool {
    slots: Arc<Semaphore>,
    waiting: Arc<AtomicUsize>,
    workers: usize,
    max_queue: usize,
}

/// Decrements the waiting count when a job leaves the queue, however it leaves.
struct Waiting<'a>(&'a AtomicUsize);

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl WorkerPool {
    /// A pool of `workers` (at least 1) concurrent jobs and `max_queue` waiting ones.
    pub fn new(workers: usize, max_queue: usize) -> Self {
        let workers = workers.max(1);
        Self { slots: Arc::new(Semaphore::new(workers)), waiting: Arc::new(AtomicUsize::new(0)), workers, max_queue }
    }

    /// Concurrent jobs.
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Jobs waiting for a worker now.
    pub fn queued(&self) -> usize {
        self.waiting.load(Ordering::SeqCst)
    }

    /// Runs `job` on a worker and returns its result; RESOURCE_EXHAUSTED when the
    /// queue is full, INTERNAL if the job panicked.
    pub async fn run<T, F>(&self, job: F) -> Result<T, ServiceError>
    where
        F: FnOnce() -> T + Send + 'static,
        T: Send + 'static,
    {
        let queued = self.waiting.fetch_add(1, Ordering::SeqCst);
        let waiting = Waiting(&self.waiting);
        if queued >= self.max_queue {
            return Err(ServiceError::exhausted(format!(
                "all {} workers are busy and {} jobs are queued (limit {}); retry later",
                self.workers, queued, self.max_queue
            )));
        }
        let permit =
            self.slots.clone().acquire_owned().await.map_err(|_| ServiceError::internal("worker pool closed"))?;
        drop(waiting);
        let handle = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            job()
        });
        handle.await.map_err(|e| ServiceError::internal(format!("worker job failed: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::error::ErrorKind;
    use std::sync::mpsc;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn bounds_concurrency_and_refuses_beyond_the_queue() {
        let pool = WorkerPool::new(1, 1);
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let (started_tx, started_rx) = tokio::sync::oneshot::channel();
        let busy = {
            let pool = pool.clone();
            tokio::spawn(async move {
                pool.run(move || {
                    let _ = started_tx.send(());
                    release_rx.recv().ok();
                    1
                })
                .await
            })
        };
        started_rx.await.unwrap();
        // One job may wait...
        let queued = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run(|| 2).await })
        };
        while pool.queued() == 0 {
            tokio::task::yield_now().await;
        }
        // ...the next is refused.
        let err = pool.run(|| 3).await.unwrap_err();
        assert_eq!(err.kind, ErrorKind::ResourceExhausted);
        assert!(err.message.contains("limit 1"), "{err}");
        release_tx.send(()).unwrap();
        assert_eq!(busy.await.unwrap().unwrap(), 1);
        assert_eq!(queued.await.unwrap().unwrap(), 2);
        assert_eq!(pool.queued(), 0);
        assert_eq!(pool.run(|| 4).await.unwrap(), 4);
    }

    #[tokio::test]
    async fn a_panicking_job_is_an_internal_error() {
        let pool = WorkerPool::new(1, 4);
        let err = pool.run(|| -> u8 { panic!("boom") }).await.unwrap_err();
        assert_eq!(err.kind, ErrorKind::Internal);
        assert_eq!(pool.run(|| 5).await.unwrap(), 5);
    }
}
