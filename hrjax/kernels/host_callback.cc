// A host function called from inside an XLA program on CPU, with the raw buffers of its operands
// and results (hrjax/kernels/host_callback.py).
//
// jax.pure_callback copies its operands onto CPU device 0 before calling Python. When the
// program itself runs on several CPU devices (shard_map over fake CPU devices), that copy waits
// for device 0, which is busy running its shard of the same program and may be waiting at a
// collective for the shard whose callback is stuck: the step deadlocks. This handler hands the
// buffers to the host function where they are, without any copy or device placement.
//
// The host function is a C function pointer (a ctypes callback, which takes the GIL itself),
// registered under a 64-bit key with hrjax_register_host_function; the program carries only the
// key (the integer attribute `key`), never the address. A program from JAX's persistent
// compilation cache, compiled by another process, then calls the function this process
// registered under that key, or fails with a clear error if there is none: an address from
// another process would be a jump into whatever this process has there.
//   int32_t fn(int64_t num_args, int64_t num_rets, void* const* data, const int32_t* dtypes,
//              const int64_t* ranks, const int64_t* dims, char* message, int64_t capacity)
// data, dtypes (XLA_FFI_DataType values) and ranks hold the operands then the results; dims
// their shapes one after the other. A non-zero return is an error whose text the function wrote
// into `message` (NUL-terminated, at most `capacity` bytes).

#include <cstdint>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using HostFunction = int32_t (*)(int64_t, int64_t, void* const*, const int32_t*, const int64_t*,
                                 const int64_t*, char*, int64_t);

std::mutex registry_mutex;
std::unordered_map<int64_t, HostFunction>& Registry() {
  static auto* registry = new std::unordered_map<int64_t, HostFunction>();  // never destroyed
  return *registry;
}

HostFunction Lookup(int64_t key) {
  std::lock_guard<std::mutex> lock(registry_mutex);
  const auto found = Registry().find(key);
  return found == Registry().end() ? nullptr : found->second;
}

struct Buffers {
  std::vector<void*> data;
  std::vector<int32_t> dtypes;
  std::vector<int64_t> ranks;
  std::vector<int64_t> dims;

  void Add(const ffi::AnyBuffer& buffer) {
    data.push_back(buffer.untyped_data());
    dtypes.push_back(static_cast<int32_t>(buffer.element_type()));
    const auto shape = buffer.dimensions();
    ranks.push_back(static_cast<int64_t>(shape.size()));
    dims.insert(dims.end(), shape.begin(), shape.end());
  }
};

ffi::Error HostCallback(ffi::RemainingArgs args, ffi::RemainingRets rets, int64_t key) {
  const HostFunction fn = Lookup(key);
  if (fn == nullptr) {
    return ffi::Error::InvalidArgument(
        "hrjax host callback: no function registered under key " + std::to_string(key) +
        " in this process (a program compiled elsewhere whose callback was never traced here)");
  }
  Buffers buffers;
  for (size_t i = 0; i < args.size(); ++i) {
    auto arg = args.get<ffi::AnyBuffer>(i);
    if (arg.has_error()) return arg.error();
    buffers.Add(arg.value());
  }
  for (size_t i = 0; i < rets.size(); ++i) {
    auto ret = rets.get<ffi::AnyBuffer>(i);
    if (ret.has_error()) return ret.error();
    buffers.Add(*ret.value());
  }
  std::string message(4096, '\0');
  const int32_t status = fn(static_cast<int64_t>(args.size()), static_cast<int64_t>(rets.size()),
                            buffers.data.data(), buffers.dtypes.data(), buffers.ranks.data(),
                            buffers.dims.data(), message.data(),
                            static_cast<int64_t>(message.size()));
  if (status != 0) {
    message.resize(message.find('\0') == std::string::npos ? message.size() : message.find('\0'));
    return ffi::Error::Internal("hrjax host callback failed: " + message);
  }
  return ffi::Error::Success();
}

}  // namespace

extern "C" void hrjax_register_host_function(int64_t key, void* function) {
  std::lock_guard<std::mutex> lock(registry_mutex);
  Registry()[key] = reinterpret_cast<HostFunction>(function);
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_host_callback, HostCallback,
                              ffi::Ffi::Bind().RemainingArgs().RemainingRets().Attr<int64_t>(
                                  "key"));
