// ParallelFor over XLA's intra-op thread pool, shared by the kernel sources.
#ifndef HRJAX_KERNELS_PARALLEL_FOR_H_
#define HRJAX_KERNELS_PARALLEL_FOR_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace hrjax {

// Runs body(chunk) for chunk in [0, n_chunks) on the caller and XLA's intra-op pool. The caller
// claims chunks itself and only waits for chunks another thread is executing, so it never
// waits on a task the pool has not started (no deadlock when called from a pool thread).
template <typename F>
inline void ParallelFor(xla::ffi::ThreadPool& pool, int64_t n_chunks, const F& body) {
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), n_chunks) - 1;
  if (helpers <= 0) {
    for (int64_t i = 0; i < n_chunks; ++i) body(i);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
  };
  auto state = std::make_shared<State>();
  const F* fn = &body;
  auto work = [state, fn, n_chunks]() {
    for (;;) {
      const int64_t i = state->next.fetch_add(1, std::memory_order_relaxed);
      if (i >= n_chunks) return;  // late tasks stop here without touching fn
      (*fn)(i);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule(decltype(work)(work));
  work();
  while (state->done.load(std::memory_order_acquire) < n_chunks) std::this_thread::yield();
}

}  // namespace hrjax

#endif  // HRJAX_KERNELS_PARALLEL_FOR_H_
