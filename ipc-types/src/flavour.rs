//! exo's iceoryx2 service flavour: iceoryx2 0.10's `ipc::Service` with every shared-memory
//! object a file under the domain's root directory instead of a POSIX shared-memory object in
//! `/dev/shm`.
//!
//! Why: `ipc::Service` puts its segments into `/dev/shm` (glibc's `shm_open`, a fixed,
//! world-writable directory) and creates the per-domain `…global_mgmt` segment mode 0666
//! (`enable_global_access(true)`, applied with `fchmod`). Any local user could truncate that
//! segment (every later node creation then waits on it), squat a segment name, or fill
//! `/dev/shm` under exod. iceoryx2 0.10 ships the file-backed implementations of every concept
//! (`dynamic_storage::file`, `shared_memory::file`, `zero_copy_connection::file`; the Windows
//! port uses them), all rooted in `config.global.root_path()`. This flavour selects them, so
//! the whole domain lives in one directory that only exo's user can open (the runtime
//! directory's `iceoryx2/`, 0700), on a tmpfs (`/run`): the same pages as `/dev/shm`, but out
//! of every other user's reach. The other associated types are those of `ipc::Service`.
//!
//! `iceoryx2::service::internal::ServiceInternal` is public but `#[doc(hidden)]`; its methods
//! all have default bodies (exactly how iceoryx2's own flavours implement it).

use core::fmt::Debug;

use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_bb_lock_free::mpmc::counting_bit_set::RelocatableCountingBitSet;
use iceoryx2_cal::event::trigger::unix_datagram_socket::GenericUnixDatagramSocketTrigger;
use iceoryx2_cal::event::trigger::State;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::*;

/// The iceoryx2 service flavour of every exo service (see the module documentation).
#[derive(Debug, Clone)]
pub struct ExoIpc {}

impl iceoryx2::service::Service for ExoIpc {
    type StaticStorage = static_storage::file::Storage;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::file::Storage<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::file::Storage<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::file::Memory<PoolAllocator>;
    type ResizableSharedMemory =
        resizable_shared_memory::dynamic::DynamicMemory<PoolAllocator, shared_memory::file::Memory<PoolAllocator>>;
    type Connection = zero_copy_connection::file::Connection;
    type Event = GenericUnixDatagramSocketTrigger<
        RelocatableCountingBitSet,
        dynamic_storage::file::Storage<State<RelocatableCountingBitSet, ()>>,
    >;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = arc_sync_policy::single_threaded::SingleThreaded<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::file::Storage<KeyType>;
    type BlackboardPayload = shared_memory::file::Memory<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<ExoIpc> for ExoIpc {}
