//! Admission control: a request enters the queue only while fewer than `max_queued_requests`
//! admitted requests are waiting or being computed and their keypoints stay within
//! `max_queued_keypoints`. Otherwise it is refused at once (RESOURCE_EXHAUSTED): the work in the
//! system never grows without bound, so the wait of an admitted request is bounded by that work
//! divided by the throughput. Reservations are lock-free and released by dropping the
//! [`Permit`], which travels with the job until it is answered or dropped. Health checks are a separate
//! gRPC service and never pass through here.

use super::error::{RejectReason, ServiceError};
use super::lifecycle::{Lifecycle, Phase};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

#[derive(Debug)]
pub struct Admission {
    max_requests: usize,
    max_cost: usize,
    requests: AtomicUsize,
    cost: AtomicUsize,
    lifecycle: Arc<Lifecycle>,
}

/// A reservation of queue capacity; dropping it gives the capacity back.
#[derive(Debug)]
pub struct Permit {
    adm: Arc<Admission>,
    cost: usize,
}

impl Drop for Permit {
    fn drop(&mut self) {
        self.adm.cost.fetch_sub(self.cost, Ordering::AcqRel);
        self.adm.requests.fetch_sub(1, Ordering::AcqRel);
    }
}

fn reserve(counter: &AtomicUsize, amount: usize, max: usize) -> Result<(), usize> {
    counter
        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |v| {
            v.checked_add(amount).filter(|&n| n <= max)
        })
        .map(|_| ())
}

impl Admission {
    /// Admission bounds; requests are refused unless `lifecycle` is serving.
    pub fn new(max_requests: usize, max_cost: usize, lifecycle: Arc<Lifecycle>) -> Arc<Self> {
        Arc::new(Admission {
            max_requests,
            max_cost,
            requests: AtomicUsize::new(0),
            cost: AtomicUsize::new(0),
            lifecycle,
        })
    }

    /// Reserve room for one request of `cost` keypoints.
    pub fn try_admit(self: &Arc<Self>, cost: usize) -> Result<Permit, ServiceError> {
        match self.lifecycle.phase() {
            Phase::Serving => {}
            Phase::Draining => return Err(ServiceError::Draining),
            Phase::Starting | Phase::Failed(_) => return Err(ServiceError::NotReady),
        }
        reserve(&self.requests, 1, self.max_requests).map_err(|queued| {
            ServiceError::Overloaded {
                reason: RejectReason::QueueRequests,
                detail: format!("{queued} requests queued, limit {}", self.max_requests),
            }
        })?;
        if let Err(queued) = reserve(&self.cost, cost, self.max_cost) {
            self.requests.fetch_sub(1, Ordering::AcqRel);
            return Err(ServiceError::Overloaded {
                reason: RejectReason::QueueKeypoints,
                detail: format!(
                    "{queued} keypoints queued, this request adds {cost}, limit {}",
                    self.max_cost
                ),
            });
        }
        Ok(Permit {
            adm: Arc::clone(self),
            cost,
        })
    }

    /// Requests currently holding a permit.
    #[cfg(test)]
    pub fn queued_requests(&self) -> usize {
        self.requests.load(Ordering::Acquire)
    }

    /// Keypoints currently holding a permit.
    #[cfg(test)]
    pub fn queued_keypoints(&self) -> usize {
        self.cost.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_and_release() {
        let life = Arc::new(Lifecycle::default());
        let a = Admission::new(2, 100, Arc::clone(&life));
        assert_eq!(a.try_admit(1).unwrap_err(), ServiceError::NotReady);
        life.serve();
        let p1 = a.try_admit(60).unwrap();
        let e = a.try_admit(60).unwrap_err();
        assert!(matches!(
            e,
            ServiceError::Overloaded {
                reason: RejectReason::QueueKeypoints,
                ..
            }
        ));
        let _p2 = a.try_admit(40).unwrap();
        let e = a.try_admit(0).unwrap_err();
        assert!(matches!(
            e,
            ServiceError::Overloaded {
                reason: RejectReason::QueueRequests,
                ..
            }
        ));
        drop(p1);
        assert_eq!(a.queued_requests(), 1);
        assert_eq!(a.queued_keypoints(), 40);
        let _p3 = a.try_admit(60).unwrap();
        life.drain();
        assert_eq!(a.try_admit(0).unwrap_err(), ServiceError::Draining);
    }
}
