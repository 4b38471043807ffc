//! The real-time plumbing of `exod run`: privileges, memory locking, scheduling, the absolute
//! sleep, and the allocation-free accounting the loop publishes. Only the daemon knows any of it.

pub mod alloc_count;
pub mod deadline;
pub mod histogram;
pub mod os;
