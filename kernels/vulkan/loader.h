// The Vulkan entry points, loaded at run time from the system loader (libvulkan.so.1) with
// dlopen, so that a binary with the Vulkan backend starts on machines without Vulkan.
#pragma once
#include <vulkan/vulkan.h>

#include <string>

namespace evla::vk {

#define EVLA_VK_GLOBAL_FNS(X)            \
  X(vkCreateInstance)                    \
  X(vkEnumerateInstanceLayerProperties)  \
  X(vkEnumerateInstanceExtensionProperties)

#define EVLA_VK_INSTANCE_FNS(X)              \
  X(vkDestroyInstance)                       \
  X(vkEnumeratePhysicalDevices)              \
  X(vkGetPhysicalDeviceProperties)           \
  X(vkGetPhysicalDeviceProperties2)          \
  X(vkGetPhysicalDeviceFeatures)             \
  X(vkGetPhysicalDeviceFeatures2)            \
  X(vkGetPhysicalDeviceQueueFamilyProperties) \
  X(vkGetPhysicalDeviceMemoryProperties)     \
  X(vkEnumerateDeviceExtensionProperties)    \
  X(vkCreateDevice)                          \
  X(vkDestroyDevice)                         \
  X(vkGetDeviceQueue)                        \
  X(vkCreateBuffer)                          \
  X(vkDestroyBuffer)                         \
  X(vkGetBufferMemoryRequirements)           \
  X(vkAllocateMemory)                        \
  X(vkFreeMemory)                            \
  X(vkBindBufferMemory)                      \
  X(vkMapMemory)                             \
  X(vkUnmapMemory)                           \
  X(vkInvalidateMappedMemoryRanges)          \
  X(vkFlushMappedMemoryRanges)               \
  X(vkCreateShaderModule)                    \
  X(vkDestroyShaderModule)                   \
  X(vkCreateDescriptorSetLayout)             \
  X(vkDestroyDescriptorSetLayout)            \
  X(vkCreatePipelineLayout)                  \
  X(vkDestroyPipelineLayout)                 \
  X(vkCreatePipelineCache)                   \
  X(vkDestroyPipelineCache)                  \
  X(vkCreateComputePipelines)                \
  X(vkDestroyPipeline)                       \
  X(vkCreateDescriptorPool)                  \
  X(vkDestroyDescriptorPool)                 \
  X(vkAllocateDescriptorSets)                \
  X(vkFreeDescriptorSets)                    \
  X(vkUpdateDescriptorSets)                  \
  X(vkCreateCommandPool)                     \
  X(vkDestroyCommandPool)                    \
  X(vkAllocateCommandBuffers)                \
  X(vkFreeCommandBuffers)                    \
  X(vkBeginCommandBuffer)                    \
  X(vkEndCommandBuffer)                      \
  X(vkCmdBindPipeline)                       \
  X(vkCmdBindDescriptorSets)                 \
  X(vkCmdPushConstants)                      \
  X(vkCmdDispatch)                           \
  X(vkCmdPipelineBarrier)                    \
  X(vkCmdCopyBuffer)                         \
  X(vkCmdFillBuffer)                         \
  X(vkCreateQueryPool)                       \
  X(vkDestroyQueryPool)                      \
  X(vkCmdResetQueryPool)                     \
  X(vkCmdWriteTimestamp)                     \
  X(vkGetQueryPoolResults)                   \
  X(vkQueueSubmit)                           \
  X(vkQueueWaitIdle)                         \
  X(vkDeviceWaitIdle)                        \
  X(vkCreateFence)                           \
  X(vkDestroyFence)                          \
  X(vkWaitForFences)                         \
  X(vkResetFences)

// Optional (extension) entry points: null when absent.
#define EVLA_VK_OPTIONAL_FNS(X)      \
  X(vkCreateDebugUtilsMessengerEXT)  \
  X(vkDestroyDebugUtilsMessengerEXT)

#define EVLA_VK_DECLARE(name) extern PFN_##name name;
EVLA_VK_GLOBAL_FNS(EVLA_VK_DECLARE)
EVLA_VK_INSTANCE_FNS(EVLA_VK_DECLARE)
EVLA_VK_OPTIONAL_FNS(EVLA_VK_DECLARE)
#undef EVLA_VK_DECLARE

// Opens the loader once (thread-safe) and loads the global entry points. Returns false with the
// reason (no libvulkan.so.1, or no vkGetInstanceProcAddr) in *why.
bool load_vulkan_loader(std::string* why);
// Loads every instance/device entry point for `instance` (through vkGetInstanceProcAddr).
void load_instance_functions(VkInstance instance);

const char* vk_result_name(VkResult r);

}  // namespace evla::vk
