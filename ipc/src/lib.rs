//! Everything that crosses a module boundary in sonicd: the iceoryx2 payloads (`#[repr(C)]` plain
//! data with fixed capacities and an explicit type name that carries the layout version), the service
//! names, and the ports that pair each publish-subscribe topic with an event service so that a
//! subscriber can sleep on a WaitSet until data arrives.

pub mod msg;
pub mod port;
pub mod services;

pub use msg::*;
pub use port::{Inbox, IpcError, Outbox, Svc, Topic, node};
