//! Camera frames: the iceoryx2 mosaic subscriber and a PNG file source.
//!
//! The camera service is a publish-subscribe service of `[u8]` with a
//! [`FrameHeader`] user header (layout in [`aerodpo_core::frame`]), named
//! [`aerodpo_core::CAMERA_SERVICE`] by default, plus an event service
//! (`{service}/ready`, see [`event_service_name`]) the publisher notifies after
//! each frame so the subscriber sleeps instead of polling. [`FrameSource::latest`]
//! hands the freshest frame to a closure *in place* (a view of the shared-memory
//! sample, no copy); older frames still queued are dropped and counted, and a
//! frame whose header and size disagree is rejected with the reason.

use aerodpo_core::{FrameError, FrameHeader, FrameLayout, FrameView, FrameViewMut};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Queue depth per subscriber: the freshest frame plus one in flight.
pub const SUBSCRIBER_BUFFER: usize = 2;
/// Samples a subscriber may hold at once.
pub const SUBSCRIBER_BORROWED: usize = 2;
/// Subscribers the camera service admits.
pub const MAX_SUBSCRIBERS: usize = 4;
/// Publishers the camera service admits.
pub const MAX_PUBLISHERS: usize = 1;

/// The event service that announces new frames on `service`.
pub fn event_service_name(service: &str) -> String {
    format!("{service}/ready")
}

/// Counters of a frame source.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FrameStats {
    /// Frames handed out.
    pub delivered: u64,
    /// Frames received but skipped because a newer one was queued.
    pub stale_dropped: u64,
    /// Frames never received (sequence gaps: overwritten before they were read).
    pub lost: u64,
    /// Frames rejected (header/size mismatch or unexpected layout).
    pub invalid: u64,
    /// Sequence number of the last frame seen.
    pub last_seq: Option<u64>,
}

/// Why a frame source failed.
#[derive(Debug, thiserror::Error)]
pub enum FrameSourceError {
    /// iceoryx2 could not set up the service or a port.
    #[error("camera service {service:?}: {what}")]
    Ipc {
        /// The service.
        service: String,
        /// What failed.
        what: String,
    },
    /// The freshest frame is malformed.
    #[error("frame {seq} rejected: {source}")]
    Invalid {
        /// Its sequence number.
        seq: u64,
        /// Why.
        source: FrameError,
    },
    /// The frame is well formed but not the layout this runtime was configured for.
    #[error("frame {seq} is {got_w}×{got_h} px ({got_views} views) but {want_w}×{want_h} is configured")]
    Layout {
        /// Its sequence number.
        seq: u64,
        /// Width received.
        got_w: u32,
        /// Height received.
        got_h: u32,
        /// Views received.
        got_views: u32,
        /// Configured width.
        want_w: u32,
        /// Configured height.
        want_h: u32,
    },
    /// A PNG could not be read.
    #[error("image {path}: {what}")]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        what: String,
    },
}

/// Something that yields camera frames.
pub trait FrameSource {
    /// Waits up to `timeout` for a frame newer than the last one handed out and
    /// calls `f` with the freshest; `Ok(None)` when none came in time.
    fn latest<R>(
        &mut self,
        timeout: Duration,
        f: impl FnOnce(&FrameView<'_>) -> R,
    ) -> Result<Option<R>, FrameSourceError>;
    /// Counters so far.
    fn stats(&self) -> FrameStats;
}

fn ipc_err(service: &str, what: impl std::fmt::Display) -> FrameSourceError {
    FrameSourceError::Ipc { service: service.to_string(), what: what.to_string() }
}

/// Checks a frame against the expected layout.
fn check_layout(view: &FrameView<'_>, want: Option<FrameLayout>) -> Result<(), FrameSourceError> {
    let Some(want) = want else { return Ok(()) };
    let got = view.layout();
    if got.width() != want.width() || got.views() != want.views() {
        return Err(FrameSourceError::Layout {
            seq: view.header().seq,
            got_w: got.width(),
            got_h: got.height(),
            got_views: got.views(),
            want_w: want.width(),
            want_h: want.height(),
        });
    }
    Ok(())
}

/// The iceoryx2 camera subscriber, woken by the frame event.
pub struct IceoryxFrameSource {
    service: String,
    listener: Listener<ipc::Service>,
    subscriber: Subscriber<ipc::Service, [u8], FrameHeader>,
    _node: Node<ipc::Service>,
    expected: Option<FrameLayout>,
    stats: FrameStats,
}

impl std::fmt::Debug for IceoryxFrameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IceoryxFrameSource").field("service", &self.service).field("stats", &self.stats).finish()
    }
}

/// The camera's publish-subscribe service and its wake-up event service, opened
/// (or created) with the one set of settings both ends must agree on.
struct CameraServices {
    node: Node<ipc::Service>,
    frames: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], FrameHeader>,
    events: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

impl CameraServices {
    fn open(service: &str) -> Result<Self, FrameSourceError> {
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| ipc_err(service, format!("node: {e:?}")))?;
        let name: ServiceName = service.try_into().map_err(|e| ipc_err(service, format!("service name: {e:?}")))?;
        let frames = node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .history_size(0)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(SUBSCRIBER_BORROWED)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| ipc_err(service, format!("publish-subscribe: {e:?}")))?;
        let ev_name = event_service_name(service);
        let ev: ServiceName =
            ev_name.as_str().try_into().map_err(|e| ipc_err(&ev_name, format!("service name: {e:?}")))?;
        let events = node
            .service_builder(&ev)
            .event()
            .open_or_create()
            .map_err(|e| ipc_err(&ev_name, format!("event: {e:?}")))?;
        Ok(CameraServices { node, frames, events })
    }
}

impl IceoryxFrameSource {
    /// Opens (or creates) the camera service `service` and its event service.
    /// Frames not of `expected` layout (when given) are rejected.
    pub fn open(service: &str, expected: Option<FrameLayout>) -> Result<Self, FrameSourceError> {
        let CameraServices { node, frames: svc, events: event } = CameraServices::open(service)?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| ipc_err(service, format!("subscriber: {e:?}")))?;
        let ev_name = event_service_name(service);
        let listener = event.listener_builder().create().map_err(|e| ipc_err(&ev_name, format!("listener: {e:?}")))?;
        Ok(IceoryxFrameSource {
            service: service.to_string(),
            listener,
            subscriber,
            _node: node,
            expected,
            stats: FrameStats::default(),
        })
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

impl FrameSource for IceoryxFrameSource {
    fn latest<R>(
        &mut self,
        timeout: Duration,
        f: impl FnOnce(&FrameView<'_>) -> R,
    ) -> Result<Option<R>, FrameSourceError> {
        let deadline = Instant::now() + timeout;
        loop {
            // Drain the queue, keeping only the newest sample.
            let mut newest = None;
            while let Some(s) =
                self.subscriber.receive().map_err(|e| ipc_err(&self.service, format!("receive: {e:?}")))?
            {
                if newest.replace(s).is_some() {
                    self.stats.stale_dropped += 1;
                }
            }
            if let Some(sample) = newest {
                let header = *sample.user_header();
                if let Some(last) = self.stats.last_seq {
                    self.stats.lost += header.seq.saturating_sub(last).saturating_sub(1);
                }
                self.stats.last_seq = Some(header.seq);
                let view = match FrameView::new(&header, sample.payload()) {
                    Ok(v) => v,
                    Err(source) => {
                        self.stats.invalid += 1;
                        return Err(FrameSourceError::Invalid { seq: header.seq, source });
                    }
                };
                if let Err(e) = check_layout(&view, self.expected) {
                    self.stats.invalid += 1;
                    return Err(e);
                }
                self.stats.delivered += 1;
                return Ok(Some(f(&view)));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Sleep until the publisher announces a frame (or the deadline).
            self.listener
                .timed_wait(|_| {}, deadline - now)
                .map_err(|e| ipc_err(&self.service, format!("wait: {e:?}")))?;
        }
    }

    fn stats(&self) -> FrameStats {
        self.stats
    }
}

/// A camera publisher for the same service (used by tests, tools and the HIL camera).
pub struct IceoryxFramePublisher {
    service: String,
    layout: FrameLayout,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    _node: Node<ipc::Service>,
    seq: u64,
}

impl std::fmt::Debug for IceoryxFramePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IceoryxFramePublisher").field("service", &self.service).field("seq", &self.seq).finish()
    }
}

impl IceoryxFramePublisher {
    /// Opens (or creates) the service for frames of `layout`.
    pub fn open(service: &str, layout: FrameLayout) -> Result<Self, FrameSourceError> {
        let CameraServices { node, frames: svc, events: event } = CameraServices::open(service)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(layout.payload_len())
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ipc_err(service, format!("publisher: {e:?}")))?;
        let ev_name = event_service_name(service);
        let notifier = event.notifier_builder().create().map_err(|e| ipc_err(&ev_name, format!("notifier: {e:?}")))?;
        Ok(IceoryxFramePublisher { service: service.to_string(), layout, publisher, notifier, _node: node, seq: 0 })
    }

    /// Publishes one frame: `fill` writes the payload in place (RGB then depth);
    /// `header` may override the header (e.g. to send a deliberately wrong one).
    /// Returns the sequence number used.
    pub fn publish(
        &mut self,
        stamp_ns: u64,
        payload_len: Option<usize>,
        header: Option<FrameHeader>,
        fill: impl FnMut(usize) -> u8,
    ) -> Result<u64, FrameSourceError> {
        let seq = self.seq;
        let len = payload_len.unwrap_or(self.layout.payload_len());
        let mut sample =
            self.publisher.loan_slice_uninit(len).map_err(|e| ipc_err(&self.service, format!("loan: {e:?}")))?;
        *sample.user_header_mut() = header.unwrap_or_else(|| self.layout.header(seq, stamp_ns));
        let sample = sample.write_from_fn(fill);
        sample.send().map_err(|e| ipc_err(&self.service, format!("send: {e:?}")))?;
        self.notifier.notify().map_err(|e| ipc_err(&self.service, format!("notify: {e:?}")))?;
        self.seq += 1;
        Ok(seq)
    }
}

impl IceoryxFramePublisher {
    /// Publishes one frame written straight into the loaned shared-memory sample:
    /// `write` gets the payload split into its RGB and depth sections (zero-copy: a
    /// renderer draws into the sample itself). Returns the sequence number used, or
    /// the writer's own error (the loan is then returned unsent).
    pub fn publish_in_place<E>(
        &mut self,
        stamp_ns: u64,
        write: impl FnOnce(FrameViewMut<'_>) -> Result<(), E>,
    ) -> Result<Result<u64, E>, FrameSourceError> {
        let seq = self.seq;
        let len = self.layout.payload_len();
        let mut sample = self.publisher.loan_slice(len).map_err(|e| ipc_err(&self.service, format!("loan: {e:?}")))?;
        *sample.user_header_mut() = self.layout.header(seq, stamp_ns);
        let view = FrameViewMut::new(self.layout, sample.payload_mut())
            .map_err(|e| ipc_err(&self.service, format!("loaned sample: {e}")))?;
        if let Err(e) = write(view) {
            return Ok(Err(e));
        }
        sample.send().map_err(|e| ipc_err(&self.service, format!("send: {e:?}")))?;
        self.notifier.notify().map_err(|e| ipc_err(&self.service, format!("notify: {e:?}")))?;
        self.seq += 1;
        Ok(Ok(seq))
    }

    /// The layout frames are published in.
    pub fn layout(&self) -> FrameLayout {
        self.layout
    }
}

/// A mosaic read from a PNG file (RGB or RGBA, 8 bit), for offline use.
#[derive(Debug, Clone)]
pub struct PngFrameSource {
    header: FrameHeader,
    rgb: Vec<u8>,
    served: bool,
    stats: FrameStats,
}

impl PngFrameSource {
    /// Reads `path`; the image must be a stack of square views (height = views × width).
    pub fn open(path: &Path) -> Result<Self, FrameSourceError> {
        let err = |what: String| FrameSourceError::Image { path: path.to_path_buf(), what };
        let img = image::open(path).map_err(|e| err(e.to_string()))?.to_rgb8();
        let (w, h) = img.dimensions();
        if w == 0 || h % w != 0 {
            return Err(err(format!("{w}×{h} px is not a stack of square views (height must be a multiple of width)")));
        }
        let layout = FrameLayout::new(w, h / w, false).map_err(|e| err(e.to_string()))?;
        Ok(PngFrameSource {
            header: layout.header(0, 0),
            rgb: img.into_raw(),
            served: false,
            stats: FrameStats::default(),
        })
    }

    /// The mosaic as a validated view.
    pub fn view(&self) -> Result<FrameView<'_>, FrameError> {
        FrameView::new(&self.header, &self.rgb)
    }
}

impl FrameSource for PngFrameSource {
    /// Serves the image once; later calls return `Ok(None)` (a file has no newer frame).
    fn latest<R>(
        &mut self,
        _timeout: Duration,
        f: impl FnOnce(&FrameView<'_>) -> R,
    ) -> Result<Option<R>, FrameSourceError> {
        if self.served {
            return Ok(None);
        }
        self.served = true;
        self.stats.delivered += 1;
        self.stats.last_seq = Some(0);
        let view =
            FrameView::new(&self.header, &self.rgb).map_err(|source| FrameSourceError::Invalid { seq: 0, source })?;
        Ok(Some(f(&view)))
    }

    fn stats(&self) -> FrameStats {
        self.stats
    }
}
