// The C side of expo-dist: a c10d TCPStore for the rendezvous and a Gloo
// process group over it (libtorch's own, in libtorch_cpu), behind a few
// extern "C" calls. Every call catches what libtorch throws and hands its
// message back; nothing here throws across the boundary.
#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#ifdef USE_C10D_GLOO
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#endif

#include <chrono>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

namespace {

char* dup(const std::string& s) {
  char* out = static_cast<char*>(std::malloc(s.size() + 1));
  if (out != nullptr) std::memcpy(out, s.c_str(), s.size() + 1);
  return out;
}

template <typename F>
int guarded(char** err, F&& f) {
  try {
    f();
    return 0;
  } catch (const std::exception& e) {
    if (err != nullptr) *err = dup(e.what());
  } catch (...) {
    if (err != nullptr) *err = dup("unknown C++ exception");
  }
  return -1;
}

// Runs `collective` on one buffer holding the n tensors end to end (one
// message instead of n), then copies the buffer back into them.
template <typename F>
void on_flat(at::Tensor** tensors, size_t n, F&& collective) {
  std::vector<at::Tensor> flat;
  flat.reserve(n);
  for (size_t i = 0; i < n; ++i) flat.push_back(tensors[i]->detach().reshape({-1}));
  std::vector<at::Tensor> buf = {at::cat(flat)};
  collective(buf);
  int64_t off = 0;
  for (size_t i = 0; i < n; ++i) {
    auto numel = tensors[i]->numel();
    tensors[i]->detach().copy_(buf[0].narrow(0, off, numel).view(tensors[i]->sizes()));
    off += numel;
  }
}

}  // namespace

struct ExpoPg {
  c10::intrusive_ptr<c10d::Store> store;
#ifdef USE_C10D_GLOO
  c10::intrusive_ptr<c10d::ProcessGroupGloo> pg;
#endif
  int world = 1;
  std::chrono::milliseconds timeout{0};
};

extern "C" {

int expo_dist_has_gloo() {
#ifdef USE_C10D_GLOO
  return 1;
#else
  return 0;
#endif
}

void expo_dist_free_str(char* s) { std::free(s); }

// Rendezvous at addr:port (rank 0 hosts the store) and a Gloo group of
// `world` ranks whose collectives give up after `timeout_ms`.
ExpoPg* expo_pg_new(const char* addr, uint16_t port, int rank, int world,
                    int64_t timeout_ms, char** err) {
  ExpoPg* out = nullptr;
  guarded(err, [&] {
#ifndef USE_C10D_GLOO
    (void)addr; (void)port; (void)rank; (void)world; (void)timeout_ms;
    throw std::runtime_error(
        "expo-dist was built without Gloo's headers: install libgloo-dev "
        "(scripts/setup.sh does) or set GLOO_INCLUDE, then rebuild");
#else
    auto timeout = std::chrono::milliseconds(timeout_ms);
    c10d::TCPStoreOptions opts;
    opts.port = port;
    opts.isServer = rank == 0;
    opts.numWorkers = world;
    opts.waitWorkers = true;
    opts.timeout = timeout;
    auto pg = std::make_unique<ExpoPg>();
    pg->store = c10::make_intrusive<c10d::TCPStore>(std::string(addr), opts);
    auto options = c10d::ProcessGroupGloo::Options::create_default(timeout);
    options->devices = {c10d::ProcessGroupGloo::createDeviceForHostname(std::string(addr))};
    pg->pg = c10::make_intrusive<c10d::ProcessGroupGloo>(pg->store, rank, world, options);
    pg->world = world;
    pg->timeout = timeout;
    out = pg.release();
#endif
  });
  return out;
}

void expo_pg_free(ExpoPg* pg) { delete pg; }


// Each of the n tensors becomes its mean over the ranks, in place.
int expo_pg_all_reduce_mean(ExpoPg* pg, at::Tensor** tensors, size_t n, char** err) {
  return guarded(err, [&] {
#ifdef USE_C10D_GLOO
    on_flat(tensors, n, [&](std::vector<at::Tensor>& buf) {
      pg->pg->allreduce(buf)->wait(pg->timeout);
      buf[0].div_(pg->world);
    });
#else
    (void)pg; (void)tensors; (void)n;
    throw std::runtime_error("expo-dist was built without Gloo");
#endif
  });
}

// Every rank's tensors become rank `root`'s, in place.
int expo_pg_broadcast(ExpoPg* pg, at::Tensor** tensors, size_t n, int root, char** err) {
  return guarded(err, [&] {
#ifdef USE_C10D_GLOO
    on_flat(tensors, n, [&](std::vector<at::Tensor>& buf) {
      c10d::BroadcastOptions opts;
      opts.rootRank = root;
      pg->pg->broadcast(buf, opts)->wait(pg->timeout);
    });
#else
    (void)pg; (void)tensors; (void)n; (void)root;
    throw std::runtime_error("expo-dist was built without Gloo");
#endif
  });
}

int expo_pg_barrier(ExpoPg* pg, char** err) {
  return guarded(err, [&] {
#ifdef USE_C10D_GLOO
    pg->pg->barrier()->wait(pg->timeout);
#else
    (void)pg;
    throw std::runtime_error("expo-dist was built without Gloo");
#endif
  });
}

}  // extern "C"
