/*
 * VK_LAYER_RNRDP_fake_external_semaphore_fd: a tiny Vulkan layer for ManiSkill2.
 *
 * sapien 2.2.2 always asks for VK_KHR_external_semaphore_fd when it creates its
 * Vulkan device, but only ever calls the extension for CUDA interop.  Mesa 25.0's
 * lavapipe does not have the extension, so device creation fails with
 * ErrorExtensionNotPresent on a machine without a GPU.  This layer
 *
 *   - lists the extension in vkEnumerateDeviceExtensionProperties when the driver
 *     below lacks it,
 *   - removes it from VkDeviceCreateInfo in vkCreateDevice (only when the driver
 *     lacks it, so a real driver keeps the real extension), and
 *   - answers the extension's two entry points with an error instead of a crash.
 *
 * It is enabled only where ManiSkill2 runs (rnrdp_sim sets VK_LAYER_PATH and
 * VK_INSTANCE_LAYERS in that process); nothing is installed system-wide.
 * Build: gcc -shared -fPIC -O2 -o librnrdp_fake_ext.so rnrdp_fake_ext.c
 */
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <vulkan/vk_layer.h>
#include <vulkan/vulkan.h>

#define LAYER_NAME "VK_LAYER_RNRDP_fake_external_semaphore_fd"
#define EXPORT __attribute__((visibility("default")))
#define MAX_OBJECTS 64

static const VkExtensionProperties FAKE_EXT = {
    VK_KHR_EXTERNAL_SEMAPHORE_FD_EXTENSION_NAME, VK_KHR_EXTERNAL_SEMAPHORE_FD_SPEC_VERSION};

/* The loader gives VkInstance and its VkPhysicalDevices the same dispatch table, so
 * its pointer (the first word of the handle) finds the instance's next layer. */
typedef void *DispatchKey;
static DispatchKey key_of(const void *handle) { return *(DispatchKey *)handle; }

typedef struct {
  DispatchKey key;
  VkInstance instance;
  PFN_vkGetInstanceProcAddr next_gipa;
  /* Resolved inside vkCreateInstance: later the loader answers next_gipa(instance, ...)
   * from the instance's finished dispatch table, i.e. from the top of the chain. */
  PFN_vkEnumerateDeviceExtensionProperties next_enum_ext;
  PFN_vkDestroyInstance next_destroy;
} InstanceEntry;

typedef struct {
  DispatchKey key;
  PFN_vkGetDeviceProcAddr next_gdpa;
  PFN_vkDestroyDevice next_destroy; /* resolved in vkCreateDevice, as for instances */
  int faked; /* the extension was asked for and stripped */
} DeviceEntry;

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static InstanceEntry instances[MAX_OBJECTS];
static DeviceEntry devices[MAX_OBJECTS];

static InstanceEntry *find_instance(DispatchKey key) {
  InstanceEntry *found = NULL, *any = NULL;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < MAX_OBJECTS; i++) {
    if (!instances[i].key) continue;
    any = &instances[i];
    if (instances[i].key == key) { found = &instances[i]; break; }
  }
  pthread_mutex_unlock(&lock);
  return found ? found : any;
}

static DeviceEntry *find_device(DispatchKey key) {
  DeviceEntry *found = NULL;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < MAX_OBJECTS; i++)
    if (devices[i].key == key) { found = &devices[i]; break; }
  pthread_mutex_unlock(&lock);
  return found;
}

/* ---------------------------------------------------------------- the stubs */

static void note_stub(const char *fn) {
  static int said = 0;
  if (!said) {
    said = 1;
    fprintf(stderr, "[" LAYER_NAME "] %s called: this driver has no external semaphores "
                    "(CUDA interop is unavailable); returning an error\n", fn);
  }
}

static VKAPI_ATTR VkResult VKAPI_CALL stub_GetSemaphoreFdKHR(VkDevice d, const VkSemaphoreGetFdInfoKHR *info, int *fd) {
  (void)d; (void)info;
  if (fd) *fd = -1;
  note_stub("vkGetSemaphoreFdKHR");
  return VK_ERROR_TOO_MANY_OBJECTS;
}

static VKAPI_ATTR VkResult VKAPI_CALL stub_ImportSemaphoreFdKHR(VkDevice d, const VkImportSemaphoreFdInfoKHR *info) {
  (void)d; (void)info;
  note_stub("vkImportSemaphoreFdKHR");
  return VK_ERROR_INVALID_EXTERNAL_HANDLE;
}

/* ---------------------------------------------------------------- instance */

static VKAPI_ATTR VkResult VKAPI_CALL layer_CreateInstance(const VkInstanceCreateInfo *ci, const VkAllocationCallbacks *alloc,
                                                           VkInstance *out) {
  VkLayerInstanceCreateInfo *link = (VkLayerInstanceCreateInfo *)ci->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_INSTANCE_CREATE_INFO && link->function == VK_LAYER_LINK_INFO))
    link = (VkLayerInstanceCreateInfo *)link->pNext;
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkGetInstanceProcAddr next_gipa = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext; /* the next layer reads its own link */
  PFN_vkCreateInstance next_create = (PFN_vkCreateInstance)next_gipa(VK_NULL_HANDLE, "vkCreateInstance");
  if (!next_create) return VK_ERROR_INITIALIZATION_FAILED;
  VkResult r = next_create(ci, alloc, out);
  if (r != VK_SUCCESS) return r;
  pthread_mutex_lock(&lock);
  int stored = 0;
  for (int i = 0; i < MAX_OBJECTS && !stored; i++)
    if (!instances[i].key) {
      instances[i] = (InstanceEntry){
          key_of(*out), *out, next_gipa,
          (PFN_vkEnumerateDeviceExtensionProperties)next_gipa(*out, "vkEnumerateDeviceExtensionProperties"),
          (PFN_vkDestroyInstance)next_gipa(*out, "vkDestroyInstance")};
      stored = 1;
    }
  pthread_mutex_unlock(&lock);
  if (!stored) fprintf(stderr, "[" LAYER_NAME "] too many instances; this one is passed through\n");
  return VK_SUCCESS;
}

static VKAPI_ATTR void VKAPI_CALL layer_DestroyInstance(VkInstance instance, const VkAllocationCallbacks *alloc) {
  DispatchKey key = key_of(instance);
  InstanceEntry *e = find_instance(key);
  if (!e || e->key != key) return;
  PFN_vkDestroyInstance next = e->next_destroy;
  pthread_mutex_lock(&lock);
  e->key = NULL;
  pthread_mutex_unlock(&lock);
  if (next) next(instance, alloc);
}

/* Whether the driver below already has the extension (then the layer does nothing). */
static int driver_has_ext(InstanceEntry *inst, VkPhysicalDevice pd) {
  PFN_vkEnumerateDeviceExtensionProperties next = inst->next_enum_ext;
  uint32_t n = 0;
  if (!next || next(pd, NULL, &n, NULL) != VK_SUCCESS) return 0;
  VkExtensionProperties *props = calloc(n ? n : 1, sizeof *props);
  if (!props) return 0;
  int has = 0;
  if (next(pd, NULL, &n, props) >= 0)
    for (uint32_t i = 0; i < n; i++)
      if (!strcmp(props[i].extensionName, FAKE_EXT.extensionName)) has = 1;
  free(props);
  return has;
}

static VKAPI_ATTR VkResult VKAPI_CALL layer_EnumerateDeviceExtensionProperties(VkPhysicalDevice pd, const char *layer,
                                                                               uint32_t *count, VkExtensionProperties *props) {
  if (layer && !strcmp(layer, LAYER_NAME)) { /* the extension this layer provides */
    if (!props) { *count = 1; return VK_SUCCESS; }
    if (*count < 1) return VK_INCOMPLETE;
    props[0] = FAKE_EXT;
    *count = 1;
    return VK_SUCCESS;
  }
  InstanceEntry *inst = find_instance(key_of(pd));
  if (!inst) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkEnumerateDeviceExtensionProperties next = inst->next_enum_ext;
  if (!next) return VK_ERROR_INITIALIZATION_FAILED;
  if (layer || driver_has_ext(inst, pd)) return next(pd, layer, count, props);
  uint32_t n = 0;
  VkResult r = next(pd, NULL, &n, NULL);
  if (r != VK_SUCCESS) return r;
  if (!props) { *count = n + 1; return VK_SUCCESS; }
  uint32_t room = *count;
  uint32_t want = n < room ? n : room;
  r = next(pd, NULL, &want, props);
  if (r < 0) return r;
  if (want < n || room < n + 1) { *count = want; return VK_INCOMPLETE; }
  props[n] = FAKE_EXT;
  *count = n + 1;
  return VK_SUCCESS;
}

/* ---------------------------------------------------------------- device */

static VKAPI_ATTR VkResult VKAPI_CALL layer_CreateDevice(VkPhysicalDevice pd, const VkDeviceCreateInfo *ci,
                                                         const VkAllocationCallbacks *alloc, VkDevice *out) {
  VkLayerDeviceCreateInfo *link = (VkLayerDeviceCreateInfo *)ci->pNext;
  while (link && !(link->sType == VK_STRUCTURE_TYPE_LOADER_DEVICE_CREATE_INFO && link->function == VK_LAYER_LINK_INFO))
    link = (VkLayerDeviceCreateInfo *)link->pNext;
  if (!link) return VK_ERROR_INITIALIZATION_FAILED;
  PFN_vkGetInstanceProcAddr next_gipa = link->u.pLayerInfo->pfnNextGetInstanceProcAddr;
  PFN_vkGetDeviceProcAddr next_gdpa = link->u.pLayerInfo->pfnNextGetDeviceProcAddr;
  link->u.pLayerInfo = link->u.pLayerInfo->pNext;
  InstanceEntry *inst = find_instance(key_of(pd));
  PFN_vkCreateDevice next_create = (PFN_vkCreateDevice)next_gipa(inst ? inst->instance : VK_NULL_HANDLE, "vkCreateDevice");
  if (!next_create) return VK_ERROR_INITIALIZATION_FAILED;

  int strip = inst && !driver_has_ext(inst, pd);
  const char **names = NULL;
  VkDeviceCreateInfo copy = *ci;
  int faked = 0;
  if (strip && ci->enabledExtensionCount) {
    names = calloc(ci->enabledExtensionCount, sizeof *names);
    if (!names) return VK_ERROR_OUT_OF_HOST_MEMORY;
    uint32_t k = 0;
    for (uint32_t i = 0; i < ci->enabledExtensionCount; i++) {
      if (!strcmp(ci->ppEnabledExtensionNames[i], FAKE_EXT.extensionName)) { faked = 1; continue; }
      names[k++] = ci->ppEnabledExtensionNames[i];
    }
    copy.enabledExtensionCount = k;
    copy.ppEnabledExtensionNames = names;
  }
  VkResult r = next_create(pd, &copy, alloc, out);
  free(names);
  if (r != VK_SUCCESS) return r;
  pthread_mutex_lock(&lock);
  int stored = 0;
  for (int i = 0; i < MAX_OBJECTS && !stored; i++)
    if (!devices[i].key) {
      devices[i] = (DeviceEntry){key_of(*out), next_gdpa, (PFN_vkDestroyDevice)next_gdpa(*out, "vkDestroyDevice"), faked};
      stored = 1;
    }
  pthread_mutex_unlock(&lock);
  if (!stored) {
    /* Without an entry no call on this device could reach the driver: refuse it cleanly. */
    PFN_vkDestroyDevice destroy = (PFN_vkDestroyDevice)next_gdpa(*out, "vkDestroyDevice");
    if (destroy) destroy(*out, alloc);
    *out = VK_NULL_HANDLE;
    return VK_ERROR_TOO_MANY_OBJECTS;
  }
  return VK_SUCCESS;
}

static VKAPI_ATTR void VKAPI_CALL layer_DestroyDevice(VkDevice device, const VkAllocationCallbacks *alloc) {
  DeviceEntry *e = find_device(key_of(device));
  if (!e) return;
  PFN_vkDestroyDevice next = e->next_destroy;
  pthread_mutex_lock(&lock);
  e->key = NULL;
  pthread_mutex_unlock(&lock);
  if (next) next(device, alloc);
}

/* ---------------------------------------------------------------- lookup
 * The entry points are static and reached through vkNegotiateLoaderLayerInterfaceVersion:
 * exported vkGet*ProcAddr symbols would be interposed by the loader's own (libvulkan is
 * already in the process), and the layer would then hand the loader back to itself. */

static VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL layer_GetDeviceProcAddr(VkDevice device, const char *name);

static PFN_vkVoidFunction own_device_fn(const char *name, int faked) {
  if (!strcmp(name, "vkGetDeviceProcAddr")) return (PFN_vkVoidFunction)layer_GetDeviceProcAddr;
  if (!strcmp(name, "vkDestroyDevice")) return (PFN_vkVoidFunction)layer_DestroyDevice;
  if (faked && !strcmp(name, "vkGetSemaphoreFdKHR")) return (PFN_vkVoidFunction)stub_GetSemaphoreFdKHR;
  if (faked && !strcmp(name, "vkImportSemaphoreFdKHR")) return (PFN_vkVoidFunction)stub_ImportSemaphoreFdKHR;
  return NULL;
}

static VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL layer_GetDeviceProcAddr(VkDevice device, const char *name) {
  DeviceEntry *e = device ? find_device(key_of(device)) : NULL;
  PFN_vkVoidFunction own = own_device_fn(name, e ? e->faked : 0);
  if (own || !e) return own;
  return e->next_gdpa(device, name);
}

static VKAPI_ATTR PFN_vkVoidFunction VKAPI_CALL layer_GetInstanceProcAddr(VkInstance instance, const char *name) {
  if (!strcmp(name, "vkGetInstanceProcAddr")) return (PFN_vkVoidFunction)layer_GetInstanceProcAddr;
  if (!strcmp(name, "vkCreateInstance")) return (PFN_vkVoidFunction)layer_CreateInstance;
  if (!strcmp(name, "vkDestroyInstance")) return (PFN_vkVoidFunction)layer_DestroyInstance;
  if (!strcmp(name, "vkEnumerateDeviceExtensionProperties")) return (PFN_vkVoidFunction)layer_EnumerateDeviceExtensionProperties;
  if (!strcmp(name, "vkCreateDevice")) return (PFN_vkVoidFunction)layer_CreateDevice;
  if (!strcmp(name, "vkGetDeviceProcAddr")) return (PFN_vkVoidFunction)layer_GetDeviceProcAddr;
  if (!instance) return NULL;
  InstanceEntry *e = find_instance(key_of(instance));
  return e ? e->next_gipa(instance, name) : NULL;
}

EXPORT VKAPI_ATTR VkResult VKAPI_CALL vkNegotiateLoaderLayerInterfaceVersion(VkNegotiateLayerInterface *v) {
  if (!v || v->sType != LAYER_NEGOTIATE_INTERFACE_STRUCT) return VK_ERROR_INITIALIZATION_FAILED;
  if (v->loaderLayerInterfaceVersion > 2) v->loaderLayerInterfaceVersion = 2;
  v->pfnGetInstanceProcAddr = layer_GetInstanceProcAddr;
  v->pfnGetDeviceProcAddr = layer_GetDeviceProcAddr;
  v->pfnGetPhysicalDeviceProcAddr = NULL;
  return VK_SUCCESS;
}
