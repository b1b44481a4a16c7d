//! Typed ports over iceoryx2: each [`Topic`] is a publish-subscribe service paired with an event
//! service of the same name, because publish-subscribe has no wake-up of its own. An [`Outbox`]
//! publishes and then notifies; an [`Inbox`] can be attached to a `WaitSet` (its file descriptor is
//! the listener's) and hands out the newest sample.

use core::fmt::Debug;
use core::marker::PhantomData;
use core::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The iceoryx2 service flavour sonicd uses: shared memory between processes.
pub type Svc = ipc::Service;

/// A failure of an iceoryx2 operation, naming the service and what was attempted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("iceoryx2 service `{service}`: {action} failed: {detail}")]
pub struct IpcError {
    /// Service name.
    pub service: &'static str,
    /// What was attempted.
    pub action: &'static str,
    /// The library's error.
    pub detail: String,
}

fn err<E: Debug>(service: &'static str, action: &'static str) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError {
        service,
        action,
        detail: format!("{e:?}"),
    }
}

/// The shipped iceoryx2 config (`config/iceoryx2.toml`): what a node uses when no file is given.
pub const EMBEDDED_CONFIG: &str = include_str!("../../config/iceoryx2.toml");

/// An iceoryx2 node named `name`, configured from the file `config` when given, otherwise from
/// [`EMBEDDED_CONFIG`] (not iceoryx2's own search, which depends on the working directory and
/// would let two processes started in different places miss each other).
pub fn node(name: &str, config: Option<&std::path::Path>) -> Result<Node<Svc>, IpcError> {
    const WHAT: &str = "node";
    let node_name: NodeName = name.try_into().map_err(err(WHAT, "naming the node"))?;
    let loaded = match config {
        Some(path) => {
            let text = path.to_string_lossy();
            let file =
                FilePath::new(text.as_bytes()).map_err(err(WHAT, "parsing the config path"))?;
            Config::from_file(&file).map_err(|e| IpcError {
                service: WHAT,
                action: "loading the iceoryx2 config",
                detail: format!("{}: {e:?}", path.display()),
            })?
        }
        None => toml::from_str(EMBEDDED_CONFIG).map_err(|e| IpcError {
            service: WHAT,
            action: "loading the embedded iceoryx2 config",
            detail: e.to_string(),
        })?,
    };
    NodeBuilder::new()
        .name(&node_name)
        .config(&loaded)
        .create::<Svc>()
        .map_err(err(WHAT, "creating the node"))
}

/// A named, typed topic.
pub struct Topic<T> {
    /// Service name (`sonic/...`).
    pub name: &'static str,
    /// Samples a subscriber buffers; older ones are overwritten (newest data wins).
    pub buffer: usize,
    _payload: PhantomData<fn() -> T>,
}

impl<T> Topic<T> {
    /// A topic named `name` whose subscribers buffer `buffer` samples.
    pub const fn new(name: &'static str, buffer: usize) -> Self {
        Self {
            name,
            buffer,
            _payload: PhantomData,
        }
    }
}

/// Publishers and subscribers a topic admits: every node may report on `sonic/health`, and
/// `sonicctl` instances and tests come and go on top; readers are every node, the recorder,
/// `sonicctl` and tests.
const MAX_PUBLISHERS: usize = 12;
const MAX_SUBSCRIBERS: usize = 16;
const MAX_NODES: usize = 32;

/// A topic's publish-subscribe service and the event service paired with it.
type Services<T> = (
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>,
    iceoryx2::service::port_factory::event::PortFactory<Svc>,
);

impl<T: ZeroCopySend + Debug + Copy + 'static> Topic<T> {
    fn services(&self, node: &Node<Svc>) -> Result<Services<T>, IpcError> {
        let name: ServiceName = self
            .name
            .try_into()
            .map_err(err(self.name, "naming the service"))?;
        let pubsub = node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .history_size(1)
            .subscriber_max_buffer_size(self.buffer)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(err(self.name, "opening the publish-subscribe service"))?;
        let event = node
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_PUBLISHERS + MAX_SUBSCRIBERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(err(self.name, "opening the event service"))?;
        Ok((pubsub, event))
    }

    /// A publishing port on `node`.
    pub fn outbox(&self, node: &Node<Svc>) -> Result<Outbox<T>, IpcError> {
        let (pubsub, event) = self.services(node)?;
        Ok(Outbox {
            name: self.name,
            publisher: pubsub
                .publisher_builder()
                .create()
                .map_err(err(self.name, "creating a publisher"))?,
            notifier: event
                .notifier_builder()
                .create()
                .map_err(err(self.name, "creating a notifier"))?,
        })
    }

    /// A subscribing port on `node`.
    pub fn inbox(&self, node: &Node<Svc>) -> Result<Inbox<T>, IpcError> {
        let (pubsub, event) = self.services(node)?;
        Ok(Inbox {
            name: self.name,
            subscriber: pubsub
                .subscriber_builder()
                .create()
                .map_err(err(self.name, "creating a subscriber"))?,
            listener: event
                .listener_builder()
                .create()
                .map_err(err(self.name, "creating a listener"))?,
        })
    }
}

/// Publishes samples of `T` and wakes the topic's listeners.
pub struct Outbox<T: ZeroCopySend + Debug + 'static> {
    name: &'static str,
    publisher: Publisher<Svc, T, ()>,
    notifier: Notifier<Svc>,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Outbox<T> {
    /// Copies `value` into shared memory, sends it, and notifies.
    pub fn publish(&self, value: &T) -> Result<(), IpcError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(err(self.name, "loaning a sample"))?;
        sample
            .write_payload(*value)
            .send()
            .map_err(err(self.name, "sending"))?;
        self.notifier
            .notify()
            .map_err(err(self.name, "notifying"))?;
        Ok(())
    }
}

/// Receives samples of `T`.
pub struct Inbox<T: ZeroCopySend + Debug + 'static> {
    name: &'static str,
    subscriber: Subscriber<Svc, T, ()>,
    listener: Listener<Svc>,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Inbox<T> {
    /// Calls `f` on every sample received since the last call, oldest first, and clears the
    /// pending notifications. Returns how many samples there were.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, IpcError> {
        self.listener
            .try_wait(|_| {})
            .map_err(err(self.name, "clearing notifications"))?;
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(err(self.name, "receiving"))?
        {
            f(sample.payload());
            n += 1;
        }
        Ok(n)
    }

    /// The newest sample received since the last call, if any (older ones are dropped).
    pub fn latest(&self) -> Result<Option<T>, IpcError> {
        let mut last = None;
        self.drain(|v| last = Some(*v))?;
        Ok(last)
    }

    /// Blocks until a notification arrives or `timeout` passes (the notification stays pending for
    /// [`Inbox::drain`]).
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let n = self
            .listener
            .timed_wait(|_| {}, timeout)
            .map_err(err(self.name, "waiting"))?;
        Ok(n > 0)
    }
}

impl<T: ZeroCopySend + Debug + 'static> FileDescriptorBased for Inbox<T> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.listener.file_descriptor()
    }
}

impl<T: ZeroCopySend + Debug + 'static> SynchronousMultiplexing for Inbox<T> {}

impl<T: ZeroCopySend + Debug + 'static> Debug for Inbox<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Inbox({})", self.name)
    }
}
