// Splitting a kernel's work over XLA's CPU thread pool, shared by jaxflock's
// hand-written kernels (jaxflock/native/build.py hashes this file into every kernel's build).
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>

#include "xla/ffi/api/ffi.h"

namespace jaxflock {

// Runs body(lo, hi) over [0, count) split into shares, on XLA's pool and here.
// At most one share per min_share items; a null pool runs everything here.
template <typename Body>
void parallel(xla::ffi::ThreadPool* pool, int64_t count, int64_t min_share, Body body) {
  const int64_t threads =
      pool ? std::max<int64_t>(1, std::min<int64_t>(pool->num_threads(), count / std::max<int64_t>(1, min_share))) : 1;
  if (threads <= 1) {
    body(0, count);
    return;
  }
  // Shares are taken from a counter by the pool's tasks and by this thread alike, and
  // this thread waits for the shares, not for the tasks: a task may start late (other
  // custom calls running at once can hold every pool thread) or never before the work is
  // done, and one that starts after finds nothing left. The state it reads is shared.
  struct State {
    std::atomic<int64_t> next{0};
    std::mutex mu;
    std::condition_variable cv;
    int64_t done = 0;
  };
  auto state = std::make_shared<State>();
  const int64_t per = (count + threads - 1) / threads;
  const std::function<void(int64_t)> share = [&](int64_t s) { body(s * per, std::min(count, (s + 1) * per)); };
  const std::function<void(int64_t)>* run = &share;  // read only while a share is left, so while this call waits
  auto work = [state, run, threads] {
    for (int64_t s; (s = state->next.fetch_add(1)) < threads;) {
      (*run)(s);
      std::lock_guard<std::mutex> lock(state->mu);
      if (++state->done == threads) state->cv.notify_all();
    }
  };
  for (int64_t t = 0; t < threads - 1; ++t) pool->Schedule([work] { work(); });
  work();
  std::unique_lock<std::mutex> lock(state->mu);
  state->cv.wait(lock, [&] { return state->done == threads; });
}

}  // namespace jaxflock
