#include "kernels/vulkan/context.h"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include "kernels/kernel_profile.h"
#include "kernels/vulkan/loader.h"
#include "kernels/vulkan/spirv.h"
#include "core/number_parse.h"

namespace evla::vk {

namespace {

[[noreturn]] void fail(ErrorKind k, const std::string& what) { throw VulkanError(k, what); }

void check(VkResult r, const char* what) {
  if (r == VK_SUCCESS) return;
  if (r == VK_ERROR_OUT_OF_DEVICE_MEMORY || r == VK_ERROR_OUT_OF_HOST_MEMORY)
    fail(ErrorKind::OutOfMemory, std::string(what) + ": " + vk_result_name(r));
  fail(ErrorKind::Runtime, std::string(what) + " failed: " + vk_result_name(r));
}

bool has_extension(const std::vector<VkExtensionProperties>& exts, const char* name) {
  for (auto& e : exts)
    if (std::strcmp(e.extensionName, name) == 0) return true;
  return false;
}

std::vector<VkExtensionProperties> device_extensions(VkPhysicalDevice pd) {
  uint32_t n = 0;
  vkEnumerateDeviceExtensionProperties(pd, nullptr, &n, nullptr);
  std::vector<VkExtensionProperties> exts(n);
  vkEnumerateDeviceExtensionProperties(pd, nullptr, &n, exts.data());
  exts.resize(n);
  return exts;
}

DeviceInfo query_device(VkPhysicalDevice pd, int index, uint32_t min_shared) {
  DeviceInfo d;
  d.index = index;
  VkPhysicalDeviceProperties p{};
  vkGetPhysicalDeviceProperties(pd, &p);
  d.name = p.deviceName;
  d.type = p.deviceType;
  d.api_version = p.apiVersion;
  d.driver_version = p.driverVersion;
  d.vendor_id = p.vendorID;
  d.device_id = p.deviceID;
  d.shared_memory = p.limits.maxComputeSharedMemorySize;
  d.max_invocations = p.limits.maxComputeWorkGroupInvocations;
  for (int i = 0; i < 3; ++i) d.max_group_count[i] = p.limits.maxComputeWorkGroupCount[i];
  d.max_storage_buffer_range = p.limits.maxStorageBufferRange;
  d.max_push_constants = p.limits.maxPushConstantsSize;

  if (d.api_version < VK_API_VERSION_1_1) {
    d.unsuitable = "Vulkan " + version_string(d.api_version) + " < 1.1";
  }
  auto exts = device_extensions(pd);
  if (d.api_version >= VK_API_VERSION_1_1) {
    VkPhysicalDeviceSubgroupProperties sg{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SUBGROUP_PROPERTIES};
    VkPhysicalDeviceMaintenance3Properties m3{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_3_PROPERTIES};
    VkPhysicalDeviceDriverPropertiesKHR drv{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES_KHR};
    sg.pNext = &m3;
    const bool has_drv = has_extension(exts, VK_KHR_DRIVER_PROPERTIES_EXTENSION_NAME);
    if (has_drv) m3.pNext = &drv;
    VkPhysicalDeviceProperties2 p2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
    p2.pNext = &sg;
    vkGetPhysicalDeviceProperties2(pd, &p2);
    d.subgroup_size = sg.subgroupSize;
    d.subgroup_ops = sg.supportedOperations;
    d.subgroup_in_compute = (sg.supportedStages & VK_SHADER_STAGE_COMPUTE_BIT) != 0;
    d.max_allocation = m3.maxMemoryAllocationSize;
    if (has_drv) {
      d.driver_name = drv.driverName;
      d.driver_info = drv.driverInfo;
    }
    VkPhysicalDevice16BitStorageFeatures s16{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_16BIT_STORAGE_FEATURES};
    VkPhysicalDeviceShaderFloat16Int8FeaturesKHR f16{
        VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SHADER_FLOAT16_INT8_FEATURES_KHR};
    if (has_extension(exts, VK_KHR_SHADER_FLOAT16_INT8_EXTENSION_NAME)) s16.pNext = &f16;
    VkPhysicalDeviceFeatures2 f2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
    f2.pNext = &s16;
    vkGetPhysicalDeviceFeatures2(pd, &f2);
    d.storage_16bit = s16.storageBuffer16BitAccess;
    d.shader_float16 = f16.shaderFloat16;
  }
  VkPhysicalDeviceMemoryProperties mp{};
  vkGetPhysicalDeviceMemoryProperties(pd, &mp);
  for (uint32_t i = 0; i < mp.memoryHeapCount; ++i)
    if (mp.memoryHeaps[i].flags & VK_MEMORY_HEAP_DEVICE_LOCAL_BIT)
      d.device_local_bytes = std::max<uint64_t>(d.device_local_bytes, mp.memoryHeaps[i].size);

  uint32_t nq = 0;
  vkGetPhysicalDeviceQueueFamilyProperties(pd, &nq, nullptr);
  std::vector<VkQueueFamilyProperties> q(nq);
  vkGetPhysicalDeviceQueueFamilyProperties(pd, &nq, q.data());
  for (uint32_t i = 0; i < nq; ++i)
    if ((q[i].queueFlags & VK_QUEUE_COMPUTE_BIT) && q[i].queueCount > 0) {
      d.compute_queue_family = static_cast<int>(i);
      d.timestamp_valid_bits = q[i].timestampValidBits;
      break;
    }
  d.timestamp_period = p.limits.timestampPeriod;
  if (d.unsuitable.empty() && d.compute_queue_family < 0) d.unsuitable = "no compute queue";
  if (d.unsuitable.empty() && d.shared_memory < min_shared)
    d.unsuitable = "shared memory " + std::to_string(d.shared_memory) + " B < required " +
                   std::to_string(min_shared) + " B";
  if (d.unsuitable.empty() && d.max_push_constants < kMaxPushBytes)
    d.unsuitable = "push constants " + std::to_string(d.max_push_constants) + " B < 128 B";
  return d;
}

int type_rank(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: return 0;
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: return 1;
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: return 2;
    case VK_PHYSICAL_DEVICE_TYPE_CPU: return 4;
    default: return 3;
  }
}

VkInstance make_instance(bool validation, bool* validation_on, std::string* why) {
  if (!load_vulkan_loader(why)) return VK_NULL_HANDLE;
  VkApplicationInfo app{VK_STRUCTURE_TYPE_APPLICATION_INFO};
  app.pApplicationName = "evla";
  app.pEngineName = "ElegantVLA";
  app.apiVersion = VK_API_VERSION_1_1;
  std::vector<const char*> layers, exts;
  bool layer_found = false, debug_utils = false;
  if (validation) {
    uint32_t n = 0;
    vkEnumerateInstanceLayerProperties(&n, nullptr);
    std::vector<VkLayerProperties> lp(n);
    vkEnumerateInstanceLayerProperties(&n, lp.data());
    for (auto& l : lp)
      if (std::strcmp(l.layerName, "VK_LAYER_KHRONOS_validation") == 0) layer_found = true;
    uint32_t ne = 0;
    vkEnumerateInstanceExtensionProperties(nullptr, &ne, nullptr);
    std::vector<VkExtensionProperties> ep(ne);
    vkEnumerateInstanceExtensionProperties(nullptr, &ne, ep.data());
    debug_utils = has_extension(ep, VK_EXT_DEBUG_UTILS_EXTENSION_NAME);
    if (layer_found) layers.push_back("VK_LAYER_KHRONOS_validation");
    if (layer_found && debug_utils) exts.push_back(VK_EXT_DEBUG_UTILS_EXTENSION_NAME);
  }
  VkInstanceCreateInfo ci{VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO};
  ci.pApplicationInfo = &app;
  ci.enabledLayerCount = static_cast<uint32_t>(layers.size());
  ci.ppEnabledLayerNames = layers.data();
  ci.enabledExtensionCount = static_cast<uint32_t>(exts.size());
  ci.ppEnabledExtensionNames = exts.data();
  VkInstance inst = VK_NULL_HANDLE;
  VkResult r = vkCreateInstance(&ci, nullptr, &inst);
  if (r != VK_SUCCESS) {
    if (why)
      *why = r == VK_ERROR_INCOMPATIBLE_DRIVER
                 ? std::string("no Vulkan driver (ICD) found: install e.g. 'mesa-vulkan-drivers' "
                               "or the GPU vendor's Vulkan driver")
                 : std::string("vkCreateInstance failed: ") + vk_result_name(r);
    return VK_NULL_HANDLE;
  }
  load_instance_functions(inst);
  if (validation_on) *validation_on = layer_found && debug_utils;
  return inst;
}

std::vector<DeviceInfo> list_devices(VkInstance inst, uint32_t min_shared,
                                     std::vector<VkPhysicalDevice>* handles) {
  uint32_t n = 0;
  vkEnumeratePhysicalDevices(inst, &n, nullptr);
  std::vector<VkPhysicalDevice> pds(n);
  if (n) vkEnumeratePhysicalDevices(inst, &n, pds.data());
  pds.resize(n);
  std::vector<DeviceInfo> out;
  for (uint32_t i = 0; i < n; ++i) out.push_back(query_device(pds[i], static_cast<int>(i), min_shared));
  if (handles) *handles = pds;
  return out;
}

VKAPI_ATTR VkBool32 VKAPI_CALL debug_callback(VkDebugUtilsMessageSeverityFlagBitsEXT severity,
                                              VkDebugUtilsMessageTypeFlagsEXT,
                                              const VkDebugUtilsMessengerCallbackDataEXT* data,
                                              void* user) {
  if (severity >= VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT && data && data->pMessage)
    static_cast<Context*>(user)->on_validation_message(data->pMessage);
  return VK_FALSE;
}

uint32_t find_memory_type(VkPhysicalDevice pd, uint32_t type_bits, MemoryKind kind,
                          uint64_t* heap_size) {
  VkPhysicalDeviceMemoryProperties mp{};
  vkGetPhysicalDeviceMemoryProperties(pd, &mp);
  auto pick = [&](VkMemoryPropertyFlags want) -> int {
    for (uint32_t i = 0; i < mp.memoryTypeCount; ++i)
      if ((type_bits & (1u << i)) && (mp.memoryTypes[i].propertyFlags & want) == want) return int(i);
    return -1;
  };
  int t = -1;
  if (kind == MemoryKind::DeviceLocal) {
    t = pick(VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT);
    if (t < 0) t = pick(0);
  } else if (kind == MemoryKind::Shared) {
    t = pick(VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT | VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT |
             VK_MEMORY_PROPERTY_HOST_COHERENT_BIT);
    if (t < 0) t = pick(VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT);
  } else {
    t = pick(VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT |
             VK_MEMORY_PROPERTY_HOST_CACHED_BIT);
    if (t < 0) t = pick(VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT);
  }
  if (t < 0) return ~0u;
  *heap_size = mp.memoryHeaps[mp.memoryTypes[t].heapIndex].size;
  return static_cast<uint32_t>(t);
}

}  // namespace

const char* error_kind_name(ErrorKind k) {
  switch (k) {
    case ErrorKind::NoLoader: return "no-loader";
    case ErrorKind::NoDevice: return "no-device";
    case ErrorKind::MissingFeature: return "missing-feature";
    case ErrorKind::OutOfMemory: return "out-of-memory";
    case ErrorKind::Pipeline: return "pipeline";
    default: return "runtime";
  }
}

const char* device_type_name(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: return "discrete-gpu";
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: return "integrated-gpu";
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: return "virtual-gpu";
    case VK_PHYSICAL_DEVICE_TYPE_CPU: return "cpu";
    default: return "other";
  }
}

std::string version_string(uint32_t v) {
  return std::to_string(VK_API_VERSION_MAJOR(v)) + "." + std::to_string(VK_API_VERSION_MINOR(v)) +
         "." + std::to_string(VK_API_VERSION_PATCH(v));
}

std::string subgroup_ops_string(uint32_t ops) {
  static const std::pair<uint32_t, const char*> names[] = {
      {VK_SUBGROUP_FEATURE_BASIC_BIT, "basic"},
      {VK_SUBGROUP_FEATURE_VOTE_BIT, "vote"},
      {VK_SUBGROUP_FEATURE_ARITHMETIC_BIT, "arithmetic"},
      {VK_SUBGROUP_FEATURE_BALLOT_BIT, "ballot"},
      {VK_SUBGROUP_FEATURE_SHUFFLE_BIT, "shuffle"},
      {VK_SUBGROUP_FEATURE_SHUFFLE_RELATIVE_BIT, "shuffle-relative"},
      {VK_SUBGROUP_FEATURE_CLUSTERED_BIT, "clustered"},
      {VK_SUBGROUP_FEATURE_QUAD_BIT, "quad"}};
  std::string s;
  for (auto& [bit, name] : names)
    if (ops & bit) s += (s.empty() ? "" : ",") + std::string(name);
  return s.empty() ? "none" : s;
}

std::vector<DeviceInfo> enumerate_devices(std::string* why) {
  VkInstance inst = make_instance(false, nullptr, why);
  if (!inst) return {};
  auto list = list_devices(inst, 16384, nullptr);
  vkDestroyInstance(inst, nullptr);
  if (list.empty() && why) *why = "no Vulkan physical device (the driver found no GPU)";
  return list;
}

int choose_device(const std::vector<DeviceInfo>& devices, int override_index) {
  if (override_index >= 0) {
    for (auto& d : devices)
      if (d.index == override_index) return d.suitable() ? d.index : -1;
    return -1;
  }
  int best = -1, best_rank = 1 << 30;
  for (auto& d : devices) {
    if (!d.suitable()) continue;
    int rank = type_rank(d.type) * 1024 + d.index;
    if (rank < best_rank) { best_rank = rank; best = d.index; }
  }
  return best;
}

int device_override_from_env() {
  const char* e = std::getenv("EVLA_VULKAN_DEVICE");
  if (!e || !*e) return -1;
  int64_t v = 0;
  // The checked parser (whole decimal string): " 1", "1x", "0x1" and values past int are malformed.
  if (!try_parse_int(e, v) || v < 0 || v > 1 << 20) return -2;  // malformed: reported by the Context
  return static_cast<int>(v);
}

bool vulkan_available(std::string* why) {
  static std::once_flag once;
  static bool ok = false;
  static std::string reason;
  std::call_once(once, [] {
    auto devs = enumerate_devices(&reason);
    if (devs.empty()) return;
    int ov = device_override_from_env();
    if (ov == -2) { reason = "EVLA_VULKAN_DEVICE is not a device index"; return; }
    int idx = choose_device(devs, ov);
    if (idx < 0) {
      reason = ov >= 0 ? "EVLA_VULKAN_DEVICE=" + std::to_string(ov) + " is not a usable device"
                       : "no Vulkan device meets the requirements";
      for (auto& d : devs)
        if (!d.suitable()) reason += "; " + d.name + ": " + d.unsuitable;
      return;
    }
    ok = true;
  });
  if (!ok && why) *why = reason;
  return ok;
}

// ---- Buffer / Pool --------------------------------------------------------------------------
VkBuffer Buffer::handle() const { return pool ? pool->buffer() : VK_NULL_HANDLE; }

Buffer Buffer::sub(uint64_t off, uint64_t bytes) const {
  if (off > size)
    throw VulkanError(ErrorKind::Runtime, "Buffer::sub: offset " + std::to_string(off) +
                                              " B past the end of a " + std::to_string(size) + " B buffer");
  if (bytes == ~uint64_t{0}) bytes = size - off;
  if (off + bytes > size)
    throw VulkanError(ErrorKind::Runtime, "Buffer::sub: bytes [" + std::to_string(off) + ", " +
                                              std::to_string(off + bytes) + ") outside a " +
                                              std::to_string(size) + " B buffer");
  if (off & 3)
    throw VulkanError(ErrorKind::Runtime, "Buffer::sub: offset " + std::to_string(off) +
                                              " B is not a multiple of 4 (kernels address 4-byte words)");
  return Buffer{pool, offset + off, bytes};
}

Pool::Pool(Context& ctx, uint64_t bytes, MemoryKind kind, std::string name)
    : ctx_(ctx), name_(std::move(name)), kind_(kind), size_((bytes + 255) & ~uint64_t{255}) {
  const DeviceInfo& d = ctx.device();
  if (size_ == 0) size_ = 256;
  if (ctx.injected_fault() == "pool" && ctx.pool_count_++ >= 2)  // the context's own two pools pass
    throw VulkanError(ErrorKind::OutOfMemory, "pool '" + name_ + "': vkAllocateMemory failed (injected by EVLA_VULKAN_FAULT=pool)");
  if (size_ > d.max_storage_buffer_range)
    throw VulkanError(ErrorKind::OutOfMemory,
                      "pool '" + name_ + "' of " + std::to_string(size_ >> 20) +
                          " MiB exceeds the device's maxStorageBufferRange (" +
                          std::to_string(d.max_storage_buffer_range >> 20) +
                          " MiB): split it into several pools");
  if (d.max_allocation && size_ > d.max_allocation)
    throw VulkanError(ErrorKind::OutOfMemory,
                      "pool '" + name_ + "' of " + std::to_string(size_ >> 20) +
                          " MiB exceeds maxMemoryAllocationSize (" +
                          std::to_string(d.max_allocation >> 20) + " MiB)");
  VkDevice dev = ctx.vk_device();
  VkBufferCreateInfo bi{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
  bi.size = size_;
  bi.usage = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_TRANSFER_SRC_BIT |
             VK_BUFFER_USAGE_TRANSFER_DST_BIT;
  bi.sharingMode = VK_SHARING_MODE_EXCLUSIVE;
  check(vkCreateBuffer(dev, &bi, nullptr, &buffer_), "vkCreateBuffer");
  VkMemoryRequirements req{};
  vkGetBufferMemoryRequirements(dev, buffer_, &req);
  uint64_t heap = 0;
  uint32_t type = find_memory_type(ctx.vk_physical(), req.memoryTypeBits, kind, &heap);
  if (type == ~0u) {
    vkDestroyBuffer(dev, buffer_, nullptr);
    throw VulkanError(ErrorKind::MissingFeature, "pool '" + name_ + "': no suitable memory type");
  }
  if (req.size > heap) {
    vkDestroyBuffer(dev, buffer_, nullptr);
    throw VulkanError(ErrorKind::OutOfMemory,
                      "out of device memory: pool '" + name_ + "' needs " +
                          std::to_string(req.size >> 20) + " MiB, the memory heap has " +
                          std::to_string(heap >> 20) + " MiB");
  }
  VkMemoryAllocateInfo ai{VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO};
  ai.allocationSize = req.size;
  ai.memoryTypeIndex = type;
  VkResult r = vkAllocateMemory(dev, &ai, nullptr, &memory_);
  if (r != VK_SUCCESS) {
    vkDestroyBuffer(dev, buffer_, nullptr);
    throw VulkanError(ErrorKind::OutOfMemory, "out of device memory: pool '" + name_ + "' of " +
                                                  std::to_string(req.size >> 20) +
                                                  " MiB: " + vk_result_name(r));
  }
  check(vkBindBufferMemory(dev, buffer_, memory_, 0), "vkBindBufferMemory");
  if (kind != MemoryKind::DeviceLocal)
    check(vkMapMemory(dev, memory_, 0, VK_WHOLE_SIZE, 0, &mapped_), "vkMapMemory");
}

Pool::~Pool() {
  VkDevice dev = ctx_.vk_device();
  if (buffer_) ctx_.forget_buffer(buffer_);
  if (mapped_) vkUnmapMemory(dev, memory_);
  if (buffer_) vkDestroyBuffer(dev, buffer_, nullptr);
  if (memory_) vkFreeMemory(dev, memory_, nullptr);
}

Buffer Pool::alloc(uint64_t bytes, uint64_t align) {
  if (align < 4) align = 4;
  uint64_t off = (used_ + align - 1) / align * align;
  uint64_t sz = (bytes + 3) & ~uint64_t{3};
  if (off + sz > size_)
    throw VulkanError(ErrorKind::OutOfMemory,
                      "pool '" + name_ + "' exhausted: " + std::to_string(bytes) +
                          " B requested, " + std::to_string(size_ - std::min(size_, off)) +
                          " B left of " + std::to_string(size_) +
                          " B (size the pools at load for the whole model)");
  used_ = off + sz;
  return Buffer{this, off, sz};
}

// ---- Context --------------------------------------------------------------------------------
Context::Context(const ContextOptions& opts) {
  try {
    create_instance(opts);
    create_device(opts);
    device_pool_ = std::make_unique<Pool>(*this, opts.device_pool_bytes, MemoryKind::DeviceLocal,
                                          "device");
    staging_pool_ = std::make_unique<Pool>(*this, opts.staging_bytes, MemoryKind::HostVisible,
                                           "staging");
  } catch (...) {
    destroy();
    throw;
  }
}

bool Context::subgroups() const {
  const uint32_t need = VK_SUBGROUP_FEATURE_BASIC_BIT | VK_SUBGROUP_FEATURE_ARITHMETIC_BIT;
  return subgroups_allowed_ && use_subgroups_ && info_.subgroup_in_compute && (info_.subgroup_ops & need) == need &&
         info_.subgroup_size >= 4;
}

void Context::create_instance(const ContextOptions& opts) {
  fault_ = opts.fault;
  if (fault_.empty() && std::getenv("EVLA_VULKAN_FAULT")) fault_ = std::getenv("EVLA_VULKAN_FAULT");
  if (!fault_.empty() && fault_ != "pool" && fault_ != "pipeline")
    throw VulkanError(ErrorKind::Runtime, "EVLA_VULKAN_FAULT must be pool or pipeline, not '" + fault_ + "'");
  subgroups_allowed_ = opts.use_subgroups && std::getenv("EVLA_VULKAN_NO_SUBGROUPS") == nullptr;
  std::string why;
  const char* env_val = std::getenv("EVLA_VULKAN_VALIDATION");
  bool want_validation = opts.validation || (env_val && std::strcmp(env_val, "1") == 0);
  bool validation_on = false;
  instance_ = make_instance(want_validation, &validation_on, &why);
  if (!instance_) {
    bool no_loader = why.find("loader") != std::string::npos;
    fail(no_loader ? ErrorKind::NoLoader : ErrorKind::NoDevice, why);
  }
  if (want_validation && !validation_on && opts.require_validation)
    fail(ErrorKind::MissingFeature,
         "validation requested but VK_LAYER_KHRONOS_validation / VK_EXT_debug_utils is missing: "
         "install the Debian package 'vulkan-validationlayers'");
  if (validation_on && vkCreateDebugUtilsMessengerEXT) {
    VkDebugUtilsMessengerCreateInfoEXT mi{VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT};
    mi.messageSeverity = VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT |
                         VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT;
    mi.messageType = VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT |
                     VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT |
                     VK_DEBUG_UTILS_MESSAGE_TYPE_PERFORMANCE_BIT_EXT;
    mi.pfnUserCallback = debug_callback;
    mi.pUserData = this;
    check(vkCreateDebugUtilsMessengerEXT(instance_, &mi, nullptr, &messenger_),
          "vkCreateDebugUtilsMessengerEXT");
  }
}

void Context::create_device(const ContextOptions& opts) {
  std::vector<VkPhysicalDevice> handles;
  auto devs = list_devices(instance_, opts.min_shared_memory, &handles);
  if (devs.empty()) fail(ErrorKind::NoDevice, "no Vulkan physical device (the driver found no GPU)");
  int ov = opts.device_index >= 0 ? opts.device_index : device_override_from_env();
  if (ov == -2) fail(ErrorKind::NoDevice, "EVLA_VULKAN_DEVICE is not a device index");
  int idx = choose_device(devs, ov);
  if (idx < 0) {
    std::string msg = ov >= 0 ? "device " + std::to_string(ov) + " is not usable"
                              : std::string("no Vulkan device meets the requirements");
    bool feature = false;
    for (auto& d : devs) {
      msg += "; [" + std::to_string(d.index) + "] " + d.name + ": " +
             (d.suitable() ? "ok" : d.unsuitable);
      if (!d.suitable() && (ov < 0 || d.index == ov)) feature = true;
    }
    fail(feature ? ErrorKind::MissingFeature : ErrorKind::NoDevice, msg);
  }
  info_ = devs[idx];
  physical_ = handles[idx];
  if (opts.require_16bit_storage && !info_.storage_16bit)
    fail(ErrorKind::MissingFeature, "device '" + info_.name + "' lacks storageBuffer16BitAccess");

  float prio = 1.f;
  VkDeviceQueueCreateInfo qi{VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO};
  qi.queueFamilyIndex = static_cast<uint32_t>(info_.compute_queue_family);
  qi.queueCount = 1;
  qi.pQueuePriorities = &prio;
  VkPhysicalDevice16BitStorageFeatures s16{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_16BIT_STORAGE_FEATURES};
  s16.storageBuffer16BitAccess = info_.storage_16bit ? VK_TRUE : VK_FALSE;
  VkDeviceCreateInfo di{VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO};
  di.pNext = &s16;
  di.queueCreateInfoCount = 1;
  di.pQueueCreateInfos = &qi;
  VkResult r = vkCreateDevice(physical_, &di, nullptr, &device_);
  if (r == VK_ERROR_FEATURE_NOT_PRESENT || r == VK_ERROR_EXTENSION_NOT_PRESENT)
    fail(ErrorKind::MissingFeature, "vkCreateDevice: " + std::string(vk_result_name(r)));
  check(r, "vkCreateDevice");
  vkGetDeviceQueue(device_, qi.queueFamilyIndex, 0, &queue_);

  VkCommandPoolCreateInfo pi{VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO};
  pi.flags = VK_COMMAND_POOL_CREATE_RESET_COMMAND_BUFFER_BIT;
  pi.queueFamilyIndex = qi.queueFamilyIndex;
  check(vkCreateCommandPool(device_, &pi, nullptr, &cmd_pool_), "vkCreateCommandPool");
  VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
  ai.commandPool = cmd_pool_;
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  check(vkAllocateCommandBuffers(device_, &ai, &xfer_cb_), "vkAllocateCommandBuffers");
  VkFenceCreateInfo fi{VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
  check(vkCreateFence(device_, &fi, nullptr, &fence_), "vkCreateFence");
  VkPipelineCacheCreateInfo ci{VK_STRUCTURE_TYPE_PIPELINE_CACHE_CREATE_INFO};
  check(vkCreatePipelineCache(device_, &ci, nullptr, &pipeline_cache_), "vkCreatePipelineCache");
  timestamps_ = opts.timestamps && info_.timestamp_valid_bits > 0 && info_.timestamp_period > 0;
  if (opts.timestamps && !timestamps_)
    std::fprintf(stderr, "vulkan: device '%s' has no timestamps on its compute queue: its dispatches are not timed\n",
                 info_.name.c_str());
}

Context::~Context() { destroy(); }

void Context::destroy() {
  if (device_) {
    vkDeviceWaitIdle(device_);
    staging_pool_.reset();
    device_pool_.reset();
    for (auto& [k, p] : pipelines_) vkDestroyPipeline(device_, p.pipeline, nullptr);
    pipelines_.clear();
    for (auto& [k, m] : modules_) vkDestroyShaderModule(device_, m, nullptr);
    modules_.clear();
    for (auto& [k, l] : pipeline_layouts_) vkDestroyPipelineLayout(device_, l, nullptr);
    pipeline_layouts_.clear();
    for (auto& [k, l] : set_layouts_) vkDestroyDescriptorSetLayout(device_, l, nullptr);
    set_layouts_.clear();
    for (auto p : desc_pools_) vkDestroyDescriptorPool(device_, p, nullptr);
    desc_pools_.clear();
    sets_.clear();
    if (pipeline_cache_) vkDestroyPipelineCache(device_, pipeline_cache_, nullptr);
    if (fence_) vkDestroyFence(device_, fence_, nullptr);
    if (cmd_pool_) vkDestroyCommandPool(device_, cmd_pool_, nullptr);
    vkDestroyDevice(device_, nullptr);
    device_ = VK_NULL_HANDLE;
  }
  if (messenger_ && vkDestroyDebugUtilsMessengerEXT)
    vkDestroyDebugUtilsMessengerEXT(instance_, messenger_, nullptr);
  messenger_ = VK_NULL_HANDLE;
  if (instance_) vkDestroyInstance(instance_, nullptr);
  instance_ = VK_NULL_HANDLE;
}

std::unique_ptr<Pool> Context::create_pool(uint64_t bytes, MemoryKind kind,
                                           const std::string& name) {
  return std::make_unique<Pool>(*this, bytes, kind, name);
}

}  // namespace evla::vk

// The allocation counter's driver-call markers (eval/alloc_counter.h); weak, so that a
// program without the counter links and calls nothing.
extern "C" void evla_driver_call_enter() __attribute__((weak));
extern "C" void evla_driver_call_exit() __attribute__((weak));

namespace evla::vk {
namespace {
struct DriverCall {
  DriverCall() {
    if (evla_driver_call_enter) evla_driver_call_enter();
  }
  ~DriverCall() {
    if (evla_driver_call_exit) evla_driver_call_exit();
  }
};
}  // namespace

void Context::submit(const Cmd& cmd) {
  if (cmd.recording()) fail(ErrorKind::Runtime, "submit: command buffer still recording");
  if (fence_pending_) wait();
  VkCommandBuffer cb = cmd.handle();
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &cb;
  {
    DriverCall dc;
    check(vkQueueSubmit(queue_, 1, &si, fence_), "vkQueueSubmit");
  }
  fence_pending_ = true;
}

void Context::run(const Cmd& cmd) {
  submit(cmd);
  wait();
  if (!timestamps_) return;
  if (KernelProfile* p = KernelProfile::installed())
    cmd.report(*p, steady_now_ns());
}

void Context::wait() {
  if (!fence_pending_) return;
  DriverCall dc;
  VkResult r = vkWaitForFences(device_, 1, &fence_, VK_TRUE, 120ull * 1000 * 1000 * 1000);
  fence_pending_ = false;
  if (r == VK_TIMEOUT) fail(ErrorKind::Runtime, "the device did not finish within 120 s");
  check(r, "vkWaitForFences");
  check(vkResetFences(device_, 1, &fence_), "vkResetFences");
}

namespace {
void begin_one_time(VkCommandBuffer cb) {
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  bi.flags = VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT;
  check(vkBeginCommandBuffer(cb, &bi), "vkBeginCommandBuffer");
}
void full_barrier(VkCommandBuffer cb, VkAccessFlags dst_access, VkPipelineStageFlags dst_stage) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = dst_access;
  vkCmdPipelineBarrier(cb, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT,
                       dst_stage, 0, 1, &mb, 0, nullptr, 0, nullptr);
}
constexpr VkAccessFlags kAllAccess = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT |
                                     VK_ACCESS_TRANSFER_READ_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
constexpr VkPipelineStageFlags kAllStages =
    VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT;
}  // namespace

const void* Context::host_ptr(const Buffer& b) const {
  if (!b || !b.pool->mapped()) return nullptr;
  return static_cast<const char*>(b.pool->mapped()) + b.offset;
}

uint64_t Context::transfer_window(uint64_t* base) const {
  // Transfers use the staging pool's unallocated tail (allocations from it stay intact).
  *base = (staging_pool_->used() + 255) & ~uint64_t{255};
  if (*base + 4096 > staging_pool_->size())
    fail(ErrorKind::OutOfMemory, "staging pool full: less than 4 KiB left for transfers");
  return (staging_pool_->size() - *base) & ~uint64_t{255};
}

void Context::upload(const Buffer& dst, const void* src, uint64_t bytes) {
  if (!dst || bytes > dst.size) fail(ErrorKind::Runtime, "upload: larger than the buffer");
  if (dst.pool == staging_pool_.get()) {
    wait();  // the staging memory may be in use by a transfer
    std::memcpy(static_cast<char*>(staging_pool_->mapped()) + dst.offset, src, bytes);
    return;
  }
  uint64_t base = 0;
  const uint64_t chunk = transfer_window(&base);
  char* window = static_cast<char*>(staging_pool_->mapped()) + base;
  for (uint64_t done = 0; done < bytes; done += chunk) {
    uint64_t n = std::min(chunk, bytes - done);
    std::memcpy(window, static_cast<const char*>(src) + done, n);
    begin_one_time(xfer_cb_);
    full_barrier(xfer_cb_, kAllAccess, kAllStages);
    VkBufferCopy c{base, dst.offset + done, n};
    vkCmdCopyBuffer(xfer_cb_, staging_pool_->buffer(), dst.handle(), 1, &c);
    full_barrier(xfer_cb_, kAllAccess, kAllStages);
    check(vkEndCommandBuffer(xfer_cb_), "vkEndCommandBuffer");
    VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
    si.commandBufferCount = 1;
    si.pCommandBuffers = &xfer_cb_;
    if (fence_pending_) wait();
    check(vkQueueSubmit(queue_, 1, &si, fence_), "vkQueueSubmit");
    fence_pending_ = true;
    wait();
  }
}

void Context::download(const Buffer& src, void* dst, uint64_t bytes) {
  if (!src || bytes > src.size) fail(ErrorKind::Runtime, "download: larger than the buffer");
  if (src.pool == staging_pool_.get()) {  // already host-visible (and a copy would overlap)
    wait();
    std::memcpy(dst, static_cast<const char*>(staging_pool_->mapped()) + src.offset, bytes);
    return;
  }
  uint64_t base = 0;
  const uint64_t chunk = transfer_window(&base);
  const char* window = static_cast<const char*>(staging_pool_->mapped()) + base;
  for (uint64_t done = 0; done < bytes; done += chunk) {
    uint64_t n = std::min(chunk, bytes - done);
    begin_one_time(xfer_cb_);
    full_barrier(xfer_cb_, kAllAccess, kAllStages);
    VkBufferCopy c{src.offset + done, base, n};
    vkCmdCopyBuffer(xfer_cb_, src.handle(), staging_pool_->buffer(), 1, &c);
    full_barrier(xfer_cb_, VK_ACCESS_HOST_READ_BIT, VK_PIPELINE_STAGE_HOST_BIT);
    check(vkEndCommandBuffer(xfer_cb_), "vkEndCommandBuffer");
    VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
    si.commandBufferCount = 1;
    si.pCommandBuffers = &xfer_cb_;
    if (fence_pending_) wait();
    check(vkQueueSubmit(queue_, 1, &si, fence_), "vkQueueSubmit");
    fence_pending_ = true;
    wait();
    std::memcpy(static_cast<char*>(dst) + done, window, n);
  }
}

void Context::fill(const Buffer& dst, uint32_t word) {
  if (!dst) return;
  if (dst.size % 4) fail(ErrorKind::Runtime, "fill: size not a multiple of 4");
  begin_one_time(xfer_cb_);
  full_barrier(xfer_cb_, kAllAccess, kAllStages);
  vkCmdFillBuffer(xfer_cb_, dst.handle(), dst.offset, dst.size, word);
  full_barrier(xfer_cb_, kAllAccess, kAllStages);
  check(vkEndCommandBuffer(xfer_cb_), "vkEndCommandBuffer");
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &xfer_cb_;
  if (fence_pending_) wait();
  check(vkQueueSubmit(queue_, 1, &si, fence_), "vkQueueSubmit");
  fence_pending_ = true;
  wait();
}

VkDescriptorSetLayout Context::set_layout(uint32_t n) {
  auto it = set_layouts_.find(n);
  if (it != set_layouts_.end()) return it->second;
  std::vector<VkDescriptorSetLayoutBinding> b(n);
  for (uint32_t i = 0; i < n; ++i) {
    b[i].binding = i;
    b[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
    b[i].descriptorCount = 1;
    b[i].stageFlags = VK_SHADER_STAGE_COMPUTE_BIT;
  }
  VkDescriptorSetLayoutCreateInfo ci{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  ci.bindingCount = n;
  ci.pBindings = b.data();
  VkDescriptorSetLayout l = VK_NULL_HANDLE;
  check(vkCreateDescriptorSetLayout(device_, &ci, nullptr, &l), "vkCreateDescriptorSetLayout");
  set_layouts_[n] = l;
  return l;
}

VkPipelineLayout Context::pipeline_layout(uint32_t n) {
  auto it = pipeline_layouts_.find(n);
  if (it != pipeline_layouts_.end()) return it->second;
  VkDescriptorSetLayout sl = set_layout(n);
  VkPushConstantRange pr{VK_SHADER_STAGE_COMPUTE_BIT, 0, kMaxPushBytes};
  VkPipelineLayoutCreateInfo ci{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  ci.setLayoutCount = 1;
  ci.pSetLayouts = &sl;
  ci.pushConstantRangeCount = 1;
  ci.pPushConstantRanges = &pr;
  VkPipelineLayout l = VK_NULL_HANDLE;
  check(vkCreatePipelineLayout(device_, &ci, nullptr, &l), "vkCreatePipelineLayout");
  pipeline_layouts_[n] = l;
  return l;
}

VkShaderModule Context::shader_module(const char* name) {
  auto it = modules_.find(name);
  if (it != modules_.end()) return it->second;
  const SpirvModule* m = nullptr;
  for (int i = 0; i < kSpirvModuleCount; ++i)
    if (std::strcmp(kSpirvModules[i].name, name) == 0) m = &kSpirvModules[i];
  if (!m) fail(ErrorKind::Pipeline, std::string("no embedded shader '") + name + "'");
  VkShaderModuleCreateInfo ci{VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO};
  ci.codeSize = m->count * 4;
  ci.pCode = m->words;
  VkShaderModule sm = VK_NULL_HANDLE;
  VkResult r = vkCreateShaderModule(device_, &ci, nullptr, &sm);
  if (r != VK_SUCCESS)
    fail(ErrorKind::Pipeline, std::string("shader '") + name + "': vkCreateShaderModule: " +
                                  vk_result_name(r));
  modules_[name] = sm;
  return sm;
}

const Pipeline& Context::pipeline(const char* shader, const uint32_t* spec, uint32_t nspec,
                                  uint32_t nbindings) {
  std::string key = std::string(shader) + "/" + std::to_string(nbindings);
  for (uint32_t i = 0; i < nspec; ++i) key += ":" + std::to_string(spec[i]);
  auto it = pipelines_.find(key);
  if (it != pipelines_.end()) return it->second;
  if (fault_ == "pipeline")
    throw VulkanError(ErrorKind::Pipeline, std::string("shader '") + shader +
                                               "': vkCreateComputePipelines failed (injected by EVLA_VULKAN_FAULT=pipeline)");
  VkShaderModule sm = shader_module(shader);
  std::vector<VkSpecializationMapEntry> entries(nspec);
  for (uint32_t i = 0; i < nspec; ++i) entries[i] = {i, i * 4, 4};
  VkSpecializationInfo si{nspec, entries.data(), nspec * 4, spec};
  VkComputePipelineCreateInfo ci{VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO};
  ci.stage.sType = VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO;
  ci.stage.stage = VK_SHADER_STAGE_COMPUTE_BIT;
  ci.stage.module = sm;
  ci.stage.pName = "main";
  ci.stage.pSpecializationInfo = nspec ? &si : nullptr;
  ci.layout = pipeline_layout(nbindings);
  Pipeline p;
  p.layout = ci.layout;
  p.bindings = nbindings;
  VkResult r = vkCreateComputePipelines(device_, pipeline_cache_, 1, &ci, nullptr, &p.pipeline);
  if (r != VK_SUCCESS)
    fail(ErrorKind::Pipeline, "pipeline '" + key + "' could not be created: " + vk_result_name(r));
  return pipelines_[key] = p;
}

VkDescriptorSet Context::descriptor_set(uint32_t n, const VkBuffer* buffers) {
  std::vector<VkBuffer> key(buffers, buffers + n);
  auto it = sets_.find(key);
  if (it != sets_.end()) return it->second.set;
  VkDescriptorSetLayout layout = set_layout(n);
  VkDescriptorSet set = VK_NULL_HANDLE;
  VkResult r = VK_ERROR_OUT_OF_POOL_MEMORY;
  if (!desc_pools_.empty()) {
    VkDescriptorSetAllocateInfo ai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
    ai.descriptorPool = desc_pools_.back();
    ai.descriptorSetCount = 1;
    ai.pSetLayouts = &layout;
    r = vkAllocateDescriptorSets(device_, &ai, &set);
  }
  if (r == VK_ERROR_OUT_OF_POOL_MEMORY || r == VK_ERROR_FRAGMENTED_POOL) {
    VkDescriptorPoolSize ps{VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, 256 * kMaxBindings};
    VkDescriptorPoolCreateInfo pi{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
    pi.flags = VK_DESCRIPTOR_POOL_CREATE_FREE_DESCRIPTOR_SET_BIT;
    pi.maxSets = 256;
    pi.poolSizeCount = 1;
    pi.pPoolSizes = &ps;
    VkDescriptorPool pool = VK_NULL_HANDLE;
    check(vkCreateDescriptorPool(device_, &pi, nullptr, &pool), "vkCreateDescriptorPool");
    desc_pools_.push_back(pool);
    VkDescriptorSetAllocateInfo ai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
    ai.descriptorPool = pool;
    ai.descriptorSetCount = 1;
    ai.pSetLayouts = &layout;
    r = vkAllocateDescriptorSets(device_, &ai, &set);
  }
  check(r, "vkAllocateDescriptorSets");
  std::vector<VkDescriptorBufferInfo> infos(n);
  std::vector<VkWriteDescriptorSet> writes(n);
  for (uint32_t i = 0; i < n; ++i) {
    infos[i] = {buffers[i], 0, VK_WHOLE_SIZE};
    writes[i] = VkWriteDescriptorSet{VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
    writes[i].dstSet = set;
    writes[i].dstBinding = i;
    writes[i].descriptorCount = 1;
    writes[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
    writes[i].pBufferInfo = &infos[i];
  }
  vkUpdateDescriptorSets(device_, n, writes.data(), 0, nullptr);
  sets_[key] = CachedSet{set, desc_pools_.back()};
  return set;
}

void Context::forget_buffer(VkBuffer buffer) {
  if (!device_ || sets_.empty()) return;
  bool waited = false;
  for (auto it = sets_.begin(); it != sets_.end();) {
    if (std::find(it->first.begin(), it->first.end(), buffer) == it->first.end()) {
      ++it;
      continue;
    }
    if (!waited) { vkDeviceWaitIdle(device_); waited = true; }
    vkFreeDescriptorSets(device_, it->second.pool, 1, &it->second.set);
    it = sets_.erase(it);
  }
}

uint64_t Context::validation_message_count() const {
  std::lock_guard<std::mutex> lock(msg_mutex_);
  return messages_.size();
}
std::vector<std::string> Context::validation_messages() const {
  std::lock_guard<std::mutex> lock(msg_mutex_);
  return messages_;
}
void Context::on_validation_message(const char* text) {
  std::lock_guard<std::mutex> lock(msg_mutex_);
  messages_.emplace_back(text);
  if (std::getenv("EVLA_VULKAN_VERBOSE")) std::fprintf(stderr, "vulkan validation: %s\n", text);
}

// ---- Cmd ------------------------------------------------------------------------------------
Cmd::Cmd(Context& ctx) : ctx_(ctx) {
  VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
  ai.commandPool = ctx.command_pool();
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  check(vkAllocateCommandBuffers(ctx.vk_device(), &ai, &cb_), "vkAllocateCommandBuffers");
  if (ctx.timestamps()) {
    VkQueryPoolCreateInfo qi{VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO};
    qi.queryType = VK_QUERY_TYPE_TIMESTAMP;
    qi.queryCount = kMaxTimestamps;
    VkResult r = vkCreateQueryPool(ctx.vk_device(), &qi, nullptr, &queries_);
    if (r != VK_SUCCESS) {
      vkFreeCommandBuffers(ctx.vk_device(), ctx.command_pool(), 1, &cb_);
      check(r, "vkCreateQueryPool");
    }
    timed_cmds_.reserve(kMaxTimestamps - 1);
    ticks_.resize(kMaxTimestamps);
  }
}

Cmd::~Cmd() {
  if (cb_) {
    ctx_.wait();
    vkFreeCommandBuffers(ctx_.vk_device(), ctx_.command_pool(), 1, &cb_);
  }
  if (queries_) vkDestroyQueryPool(ctx_.vk_device(), queries_, nullptr);
}

void Cmd::stamp(const char* name, uint32_t gx, uint32_t gy, uint32_t gz) {
  if (!queries_) return;
  if (timed_ >= kMaxTimestamps) {
    ++untimed_;
    return;
  }
  // BOTTOM_OF_PIPE: written once every earlier command has finished.
  vkCmdWriteTimestamp(cb_, VK_PIPELINE_STAGE_BOTTOM_OF_PIPE_BIT, queries_, timed_++);
  if (name) timed_cmds_.push_back({name, {gx, gy, gz}});
}

void Cmd::report(KernelProfile& profile, int64_t end_ns) const {
  if (!queries_ || timed_ < 2) return;
  DriverCall dc;
  check(vkGetQueryPoolResults(ctx_.vk_device(), queries_, 0, timed_, timed_ * sizeof(uint64_t), ticks_.data(),
                              sizeof(uint64_t), VK_QUERY_RESULT_64_BIT | VK_QUERY_RESULT_WAIT_BIT),
        "vkGetQueryPoolResults");
  const uint32_t bits = ctx_.device().timestamp_valid_bits;
  const uint64_t mask = bits >= 64 ? ~0ull : (1ull << bits) - 1;
  const double ns_per_tick = ctx_.device().timestamp_period;
  const uint64_t last = ticks_[timed_ - 1];
  auto host_ns = [&](uint64_t t) {  // the GPU's interval to the last timestamp, back from end_ns
    return end_ns - static_cast<int64_t>(static_cast<double>((last - t) & mask) * ns_per_tick);
  };
  for (uint32_t i = 0; i + 1 < timed_; ++i) {
    const Timed& c = timed_cmds_[i];
    profile.record(c.name, 0, c.grid[0], c.grid[1], c.grid[2], -1, host_ns(ticks_[i]), host_ns(ticks_[i + 1]));
  }
}

void Cmd::begin() {
  ctx_.wait();  // a command buffer must not be re-recorded while in flight
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  check(vkBeginCommandBuffer(cb_, &bi), "vkBeginCommandBuffer");
  recording_ = true;
  pending_reads_.clear();
  pending_writes_.clear();
  dispatches_ = barriers_ = 0;
  // Make the previous submission's writes (and transfers) visible to this one.
  full_barrier(cb_, kAllAccess, kAllStages);
  timed_ = untimed_ = 0;
  timed_cmds_.clear();
  if (queries_) {
    vkCmdResetQueryPool(cb_, queries_, 0, kMaxTimestamps);
    stamp(nullptr, 0, 0, 0);  // query 0: the start
  }
}

void Cmd::end() {
  // Writes of this submission become available to the host (readback) and the next submission.
  full_barrier(cb_, kAllAccess | VK_ACCESS_HOST_READ_BIT, kAllStages | VK_PIPELINE_STAGE_HOST_BIT);
  check(vkEndCommandBuffer(cb_), "vkEndCommandBuffer");
  recording_ = false;
}

void Cmd::barrier() {
  full_barrier(cb_, kAllAccess, kAllStages);
  ++barriers_;
  pending_reads_.clear();
  pending_writes_.clear();
}

void Cmd::track(std::initializer_list<Range> reads, std::initializer_list<Range> writes) {
  auto overlaps = [](const Range& a, const std::vector<Range>& list) {
    for (auto& b : list)
      if (a.buffer == b.buffer && a.begin < b.end && b.begin < a.end) return true;
    return false;
  };
  bool hazard = false;
  for (auto& r : reads) hazard = hazard || overlaps(r, pending_writes_);
  for (auto& w : writes)
    hazard = hazard || overlaps(w, pending_writes_) || overlaps(w, pending_reads_);
  if (hazard) barrier();
  pending_reads_.insert(pending_reads_.end(), reads.begin(), reads.end());
  pending_writes_.insert(pending_writes_.end(), writes.begin(), writes.end());
}

void Cmd::dispatch(const char* shader, std::initializer_list<uint32_t> spec,
                   std::initializer_list<Buffer> bindings, const void* push, uint32_t push_bytes,
                   uint32_t gx, uint32_t gy, uint32_t gz, std::initializer_list<Range> reads,
                   std::initializer_list<Range> writes) {
  if (!recording_) fail(ErrorKind::Runtime, std::string(shader) + ": Cmd is not recording");
  if (push_bytes > kMaxPushBytes) fail(ErrorKind::Runtime, "push constants too large");
  if (gx == 0 || gy == 0 || gz == 0) return;
  const DeviceInfo& d = ctx_.device();
  if (gx > d.max_group_count[0] || gy > d.max_group_count[1] || gz > d.max_group_count[2])
    fail(ErrorKind::Runtime, std::string(shader) + ": dispatch exceeds maxComputeWorkGroupCount");
  const uint32_t n = static_cast<uint32_t>(bindings.size());
  VkBuffer handles[kMaxBindings];
  uint32_t i = 0;
  for (auto& b : bindings) {
    if (!b) fail(ErrorKind::Runtime, std::string(shader) + ": unbound buffer");
    handles[i++] = b.handle();
  }
  const Pipeline& p = ctx_.pipeline(shader, spec.begin(), static_cast<uint32_t>(spec.size()), n);
  VkDescriptorSet set = ctx_.descriptor_set(n, handles);
  track(reads, writes);
  uint8_t pc[kMaxPushBytes] = {};
  std::memcpy(pc, push, push_bytes);
  vkCmdBindPipeline(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, p.pipeline);
  vkCmdBindDescriptorSets(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, p.layout, 0, 1, &set, 0, nullptr);
  vkCmdPushConstants(cb_, p.layout, VK_SHADER_STAGE_COMPUTE_BIT, 0, kMaxPushBytes, pc);
  vkCmdDispatch(cb_, gx, gy, gz);
  ++dispatches_;
  stamp(shader, gx, gy, gz);
}

void Cmd::copy(const Buffer& src, const Buffer& dst, uint64_t bytes) {
  if (!recording_) fail(ErrorKind::Runtime, "copy: Cmd is not recording");
  track({Range{src.handle(), src.offset, src.offset + bytes}},
        {Range{dst.handle(), dst.offset, dst.offset + bytes}});
  VkBufferCopy c{src.offset, dst.offset, bytes};
  vkCmdCopyBuffer(cb_, src.handle(), dst.handle(), 1, &c);
  stamp("copy", static_cast<uint32_t>(bytes / 4), 1, 1);
}

void Cmd::fill(const Buffer& dst, uint32_t word) {
  if (!recording_) fail(ErrorKind::Runtime, "fill: Cmd is not recording");
  if (dst.size % 4) fail(ErrorKind::Runtime, "fill: size not a multiple of 4");
  track({}, {range_of(dst)});
  vkCmdFillBuffer(cb_, dst.handle(), dst.offset, dst.size, word);
  stamp("fill", static_cast<uint32_t>(dst.size / 4), 1, 1);
}

}  // namespace evla::vk

namespace evla::vk {

int print_devices(FILE* out, int override_index) {
  std::string why;
  auto devs = enumerate_devices(&why);
  if (devs.empty()) {
    std::fprintf(out, "Vulkan: no device: %s\n", why.c_str());
    return -1;
  }
  int ov = override_index >= 0 ? override_index : device_override_from_env();
  int chosen = ov == -2 ? -1 : choose_device(devs, ov);
  std::fprintf(out, "Vulkan devices (%zu); choice: %s\n", devs.size(),
               override_index >= 0 ? "--device override"
               : ov >= 0          ? "EVLA_VULKAN_DEVICE override"
                                  : "discrete > integrated > virtual > other > cpu");
  for (const DeviceInfo& d : devs) {
    std::fprintf(out, "  [%d] %s%s\n", d.index, d.name.c_str(),
                 d.index == chosen ? "   <- chosen" : "");
    std::fprintf(out, "      type %s, Vulkan %s, vendor 0x%04x device 0x%04x\n",
                 device_type_name(d.type), version_string(d.api_version).c_str(), d.vendor_id,
                 d.device_id);
    std::fprintf(out, "      driver %s%s%s (version 0x%08x)\n",
                 d.driver_name.empty() ? "?" : d.driver_name.c_str(),
                 d.driver_info.empty() ? "" : ", ", d.driver_info.c_str(), d.driver_version);
    std::fprintf(out, "      16-bit storage %s, shaderFloat16 %s\n", d.storage_16bit ? "yes" : "no",
                 d.shader_float16 ? "yes" : "no");
    std::fprintf(out, "      subgroup size %u, ops %s%s\n", d.subgroup_size,
                 subgroup_ops_string(d.subgroup_ops).c_str(),
                 d.subgroup_in_compute ? "" : " (not in compute)");
    std::fprintf(out,
                 "      shared memory %u B, max workgroup invocations %u, push constants %u B, "
                 "device-local memory %llu MiB, max buffer range %llu MiB\n",
                 d.shared_memory, d.max_invocations, d.max_push_constants,
                 static_cast<unsigned long long>(d.device_local_bytes >> 20),
                 static_cast<unsigned long long>(d.max_storage_buffer_range >> 20));
    if (!d.suitable()) std::fprintf(out, "      NOT USABLE: %s\n", d.unsuitable.c_str());
  }
  if (chosen < 0)
    std::fprintf(out, "  no usable device%s\n",
                 ov >= 0 ? (" (override " + std::to_string(ov) + " is not usable)").c_str() : "");
  return chosen;
}

}  // namespace evla::vk
