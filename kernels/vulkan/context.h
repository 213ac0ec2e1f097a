// The Vulkan compute device: instance, physical-device choice, one compute queue, memory pools
// allocated up front, pipelines (tile sizes as specialization constants, shapes as push
// constants), descriptor sets made when a command buffer is recorded (at load), and reusable
// command buffers with automatic barriers between dependent dispatches. docs/VULKAN.md.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <cstdio>
#include <initializer_list>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "core/error.h"

namespace evla {
class KernelProfile;
}

namespace evla::vk {

// ---- errors ---------------------------------------------------------------------------------
enum class ErrorKind { NoLoader, NoDevice, MissingFeature, OutOfMemory, Pipeline, Runtime };
const char* error_kind_name(ErrorKind k);

class VulkanError : public evla::Error {
 public:
  VulkanError(ErrorKind kind, const std::string& what)
      : evla::Error("vulkan: " + what), kind_(kind) {}
  ErrorKind kind() const { return kind_; }

 private:
  ErrorKind kind_;
};

// ---- devices --------------------------------------------------------------------------------
struct DeviceInfo {
  int index = -1;  // position in vkEnumeratePhysicalDevices
  std::string name;
  VkPhysicalDeviceType type = VK_PHYSICAL_DEVICE_TYPE_OTHER;
  uint32_t api_version = 0, driver_version = 0, vendor_id = 0, device_id = 0;
  std::string driver_name, driver_info;  // VK_KHR_driver_properties where present
  bool storage_16bit = false;            // storageBuffer16BitAccess
  bool shader_float16 = false;           // shaderFloat16 (VK_KHR_shader_float16_int8)
  uint32_t subgroup_size = 0;
  uint32_t subgroup_ops = 0;  // VkSubgroupFeatureFlags
  bool subgroup_in_compute = false;
  uint32_t shared_memory = 0;  // maxComputeSharedMemorySize, bytes
  uint32_t max_invocations = 0;
  uint32_t max_group_count[3] = {0, 0, 0};
  uint64_t max_storage_buffer_range = 0;
  uint32_t max_push_constants = 0;
  uint64_t max_allocation = 0;  // maxMemoryAllocationSize (1.1)
  uint64_t device_local_bytes = 0;
  int compute_queue_family = -1;
  uint32_t timestamp_valid_bits = 0;  // of the compute queue family (0: no timestamps)
  float timestamp_period = 0;         // ns per timestamp tick
  std::string unsuitable;  // empty when the device meets the backend's requirements
  bool suitable() const { return unsuitable.empty(); }
};

const char* device_type_name(VkPhysicalDeviceType t);
std::string subgroup_ops_string(uint32_t ops);
std::string version_string(uint32_t v);

// Every physical device (an empty list and *why set when there is no loader, ICD or device).
std::vector<DeviceInfo> enumerate_devices(std::string* why = nullptr);
// Rank order: discrete GPU, integrated GPU, virtual GPU, other, CPU (lavapipe, SwiftShader);
// ties by index; unsuitable devices never. override_index >= 0 picks that device (or -1 if it
// does not exist or is unsuitable). Returns -1 when nothing fits.
int choose_device(const std::vector<DeviceInfo>& devices, int override_index = -1);
// The override from EVLA_VULKAN_DEVICE, or -1.
int device_override_from_env();
// True when a Vulkan context can be made (a loader, an ICD and a suitable device). Cached.
bool vulkan_available(std::string* why = nullptr);

// ---- memory ---------------------------------------------------------------------------------
class Context;
class Pool;

// DeviceLocal: kernels only. HostVisible: mapped, host-cached where possible (staging, readback).
// Shared: mapped and read/written by both: device-local host-visible memory where the device has
// it (all memory on the UMA boards, the BAR window on a discrete GPU), else host-visible.
enum class MemoryKind { DeviceLocal, HostVisible, Shared };

// A byte range of a pool's VkBuffer. Offsets are multiples of 4 (kernels index F32 elements).
struct Buffer {
  Pool* pool = nullptr;
  uint64_t offset = 0;  // bytes, into the pool's buffer
  uint64_t size = 0;    // bytes
  explicit operator bool() const { return pool != nullptr; }
  VkBuffer handle() const;
  uint32_t word_offset() const { return static_cast<uint32_t>(offset / 4); }
  uint64_t floats() const { return size / 4; }
  // [off, off+bytes) of this buffer (bytes == ~0: to the end).
  Buffer sub(uint64_t off, uint64_t bytes = ~uint64_t{0}) const;
  Buffer sub_floats(uint64_t first, uint64_t n = ~uint64_t{0}) const {
    return sub(first * 4, n == ~uint64_t{0} ? n : n * 4);
  }
};

// One VkDeviceMemory + one VkBuffer over all of it, allocated when the pool is made;
// suballocated by a bump pointer (mark / reset for scoped scratch). Never grows.
class Pool {
 public:
  Pool(Context& ctx, uint64_t bytes, MemoryKind kind, std::string name);
  ~Pool();
  Pool(const Pool&) = delete;
  Pool& operator=(const Pool&) = delete;

  Buffer alloc(uint64_t bytes, uint64_t align = 256);
  Buffer alloc_floats(uint64_t n) { return alloc(n * 4); }
  uint64_t mark() const { return used_; }
  void reset(uint64_t mark = 0) { used_ = mark; }
  uint64_t size() const { return size_; }
  uint64_t used() const { return used_; }
  VkBuffer buffer() const { return buffer_; }
  void* mapped() const { return mapped_; }  // non-null for host-visible pools
  MemoryKind kind() const { return kind_; }
  const std::string& name() const { return name_; }
  Context& context() const { return ctx_; }

 private:
  Context& ctx_;
  std::string name_;
  MemoryKind kind_;
  uint64_t size_ = 0, used_ = 0;
  VkBuffer buffer_ = VK_NULL_HANDLE;
  VkDeviceMemory memory_ = VK_NULL_HANDLE;
  void* mapped_ = nullptr;
};

// ---- command buffers ------------------------------------------------------------------------
// A byte range read or written by a dispatch (for the barrier tracker).
struct Range {
  VkBuffer buffer = VK_NULL_HANDLE;
  uint64_t begin = 0, end = 0;
};
inline Range range_of(const Buffer& b) { return Range{b.handle(), b.offset, b.offset + b.size}; }

// A reusable primary command buffer. Record once (begin, kernel calls, end), submit many times.
// Each dispatch names what it reads and writes; a barrier is inserted only when a dispatch reads
// or writes bytes that an earlier dispatch since the last barrier wrote (or writes bytes one
// read).
class Cmd {
 public:
  Cmd(Context& ctx);
  ~Cmd();
  Cmd(const Cmd&) = delete;
  Cmd& operator=(const Cmd&) = delete;

  void begin();
  void end();
  Context& context() const { return ctx_; }
  VkCommandBuffer handle() const { return cb_; }
  bool recording() const { return recording_; }

  // Records one compute dispatch of `shader` (the shaders/<name>.comp module). With timestamps
  // (ContextOptions::timestamps) a GPU timestamp follows it, and the Cmd keeps the `shader`
  // pointer as the event's name: pass a string literal.
  void dispatch(const char* shader, std::initializer_list<uint32_t> spec,
                std::initializer_list<Buffer> bindings, const void* push, uint32_t push_bytes,
                uint32_t gx, uint32_t gy, uint32_t gz, std::initializer_list<Range> reads,
                std::initializer_list<Range> writes);
  void copy(const Buffer& src, const Buffer& dst, uint64_t bytes);
  void fill(const Buffer& dst, uint32_t word);
  void barrier();  // a full compute/transfer memory barrier (normally automatic)

  uint32_t dispatches() const { return dispatches_; }
  uint32_t barriers() const { return barriers_; }

  // Commands timed by timestamps (0 without them), and those past kMaxTimestamps left untimed.
  uint32_t timed() const { return timed_ ? timed_ - 1 : 0; }
  uint32_t untimed() const { return untimed_; }
  static constexpr uint32_t kMaxTimestamps = 1024;
  // After the Cmd's last run has finished (host clock end_ns, steady_clock): each timed command
  // as a kernel event (its shader, or "copy" / "fill"; dims: the workgroup grid) of `profile`, laid
  // out back from end_ns by the GPU's own intervals. No allocation.
  void report(KernelProfile& profile, int64_t end_ns) const;

 private:
  void track(std::initializer_list<Range> reads, std::initializer_list<Range> writes);
  void stamp(const char* name, uint32_t gx, uint32_t gy, uint32_t gz);
  Context& ctx_;
  VkCommandBuffer cb_ = VK_NULL_HANDLE;
  bool recording_ = false;
  std::vector<Range> pending_reads_, pending_writes_;
  uint32_t dispatches_ = 0, barriers_ = 0;
  // Timestamps: query i + 1 follows command i; query 0 the start of the buffer.
  VkQueryPool queries_ = VK_NULL_HANDLE;
  struct Timed {
    const char* name;
    uint32_t grid[3];
  };
  std::vector<Timed> timed_cmds_;
  mutable std::vector<uint64_t> ticks_;
  uint32_t timed_ = 0, untimed_ = 0;
};

// ---- the context ----------------------------------------------------------------------------
struct ContextOptions {
  int device_index = -1;        // >= 0: that device (else EVLA_VULKAN_DEVICE, else the ranking)
  bool validation = false;      // VK_LAYER_KHRONOS_validation + a debug-utils messenger
  bool require_validation = false;  // throw when the layer is missing (the test suite)
  uint64_t device_pool_bytes = 64ull << 20;  // the default device-local pool
  uint64_t staging_bytes = 8ull << 20;       // host-visible staging / readback
  uint32_t min_shared_memory = 16384;        // required maxComputeSharedMemorySize
  bool require_16bit_storage = false;
  // Fault injection for the error-path tests: "pool" makes every pool made after the context
  // fail as out of memory, "pipeline" every pipeline creation. Default: EVLA_VULKAN_FAULT.
  std::string fault;
  bool use_subgroups = true;  // subgroup reductions where the device has them
                              // (EVLA_VULKAN_NO_SUBGROUPS=1 turns them off)
  // A GPU timestamp after every dispatch of every Cmd recorded from then on; a run then reports
  // each dispatch as a kernel event to the calling thread's KernelProfile (kernels/kernel_profile.h),
  // if one is installed (`--trace`). Off: no query pools, nothing recorded.
  bool timestamps = false;
};

struct Pipeline {
  VkPipeline pipeline = VK_NULL_HANDLE;
  VkPipelineLayout layout = VK_NULL_HANDLE;
  uint32_t bindings = 0;
};

constexpr uint32_t kMaxPushBytes = 128;
constexpr uint32_t kMaxBindings = 8;

class Context {
 public:
  explicit Context(const ContextOptions& opts = {});
  ~Context();
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;

  const DeviceInfo& device() const { return info_; }
  const std::string& injected_fault() const { return fault_; }
  // True when kernels should use the subgroup variants of their reductions: the option is on and
  // the device supports basic + arithmetic subgroup operations in compute shaders.
  bool subgroups() const;
  void set_use_subgroups(bool on) { use_subgroups_ = on; }  // (never overrides the env switch)
  VkDevice vk_device() const { return device_; }
  VkPhysicalDevice vk_physical() const { return physical_; }
  VkQueue queue() const { return queue_; }
  VkCommandPool command_pool() const { return cmd_pool_; }

  Pool& pool() { return *device_pool_; }      // the default device-local pool
  // Host-visible, mapped. Buffers allocated from it are host-readable directly; blocking
  // transfers use its unallocated tail.
  Pool& staging() { return *staging_pool_; }
  std::unique_ptr<Pool> create_pool(uint64_t bytes, MemoryKind kind, const std::string& name);
  Buffer alloc(uint64_t bytes) { return device_pool_->alloc(bytes); }
  Buffer alloc_floats(uint64_t n) { return device_pool_->alloc(n * 4); }

  // Host pointer to a Buffer of a host-visible pool (e.g. the staging pool), else null. The
  // per-step readback pattern: allocate a small staging Buffer at load, end the step's Cmd with
  // cmd.copy(result, it, bytes), and read it here after ctx.run / ctx.wait (no allocation, no
  // extra submit).
  const void* host_ptr(const Buffer& b) const;

  // Blocking transfers through the staging pool (load time and tests; not for a step).
  void upload(const Buffer& dst, const void* src, uint64_t bytes);
  void download(const Buffer& src, void* dst, uint64_t bytes);
  void fill(const Buffer& dst, uint32_t word);

  std::unique_ptr<Cmd> new_cmd() { return std::make_unique<Cmd>(*this); }
  void submit(const Cmd& cmd);  // queue it (fence-signalled)
  void wait();                  // wait for the last submit
  // submit + wait; with timestamps and an installed KernelProfile, reports the Cmd's commands.
  void run(const Cmd& cmd);
  // ContextOptions::timestamps, on a device whose compute queue has them.
  bool timestamps() const { return timestamps_; }

  // Pipelines and descriptor sets (used by kernels/vulkan/ops.cpp while recording).
  const Pipeline& pipeline(const char* shader, const uint32_t* spec, uint32_t nspec,
                           uint32_t nbindings);
  VkDescriptorSet descriptor_set(uint32_t nbindings, const VkBuffer* buffers);
  // Frees the cached descriptor sets that name `buffer` (called when a pool is destroyed: a
  // later buffer may reuse the handle value). Command buffers recorded with it are invalid.
  void forget_buffer(VkBuffer buffer);
  size_t pipeline_count() const { return pipelines_.size(); }
  size_t descriptor_set_count() const { return sets_.size(); }

  // Validation-layer messages (warnings and errors) seen since the context was made.
  bool validation_enabled() const { return messenger_ != VK_NULL_HANDLE; }
  uint64_t validation_message_count() const;
  std::vector<std::string> validation_messages() const;
  void on_validation_message(const char* text);

 private:
  void destroy();
  uint64_t transfer_window(uint64_t* base) const;
  void create_instance(const ContextOptions& opts);
  void create_device(const ContextOptions& opts);
  VkDescriptorSetLayout set_layout(uint32_t nbindings);
  VkPipelineLayout pipeline_layout(uint32_t nbindings);
  VkShaderModule shader_module(const char* name);

  VkInstance instance_ = VK_NULL_HANDLE;
  VkDebugUtilsMessengerEXT messenger_ = VK_NULL_HANDLE;
  VkPhysicalDevice physical_ = VK_NULL_HANDLE;
  VkDevice device_ = VK_NULL_HANDLE;
  VkQueue queue_ = VK_NULL_HANDLE;
  VkCommandPool cmd_pool_ = VK_NULL_HANDLE;
  VkCommandBuffer xfer_cb_ = VK_NULL_HANDLE;
  VkFence fence_ = VK_NULL_HANDLE;
  bool fence_pending_ = false;
  bool use_subgroups_ = true;
  bool timestamps_ = false;
  std::string fault_;  // ContextOptions::fault
  int pool_count_ = 0;  // pools made so far (fault injection)
  friend class Pool;
  bool subgroups_allowed_ = true;  // ContextOptions::use_subgroups and not EVLA_VULKAN_NO_SUBGROUPS
  VkPipelineCache pipeline_cache_ = VK_NULL_HANDLE;
  DeviceInfo info_;
  std::unique_ptr<Pool> device_pool_, staging_pool_;

  std::map<uint32_t, VkDescriptorSetLayout> set_layouts_;
  std::map<uint32_t, VkPipelineLayout> pipeline_layouts_;
  std::map<std::string, VkShaderModule> modules_;
  std::map<std::string, Pipeline> pipelines_;
  std::vector<VkDescriptorPool> desc_pools_;
  struct CachedSet {
    VkDescriptorSet set;
    VkDescriptorPool pool;
  };
  std::map<std::vector<VkBuffer>, CachedSet> sets_;

  mutable std::mutex msg_mutex_;
  std::vector<std::string> messages_;
};

}  // namespace evla::vk

namespace evla::vk {
// Prints every Vulkan device (type, API version, driver, 16-bit storage, subgroup size and ops,
// shared memory) and marks the one the backend would choose (override_index as for
// choose_device; -1: EVLA_VULKAN_DEVICE or the ranking). Returns the chosen index or -1.
int print_devices(FILE* out, int override_index = -1);
}  // namespace evla::vk
