// Locomotion physics as an XLA FFI custom call: FRAME_SKIP native `mj_step`s per row of a
// packed state batch, on the calling XLA thread, with no Python and no GIL.
//
// Built on first use by `rdm_jax.envs.native_ffi` (a C++17 compiler; XLA's FFI headers from
// jaxlib; MuJoCo's headers and library from the `mujoco` wheel, whose loaded copy it links). Each row of the input is
// [qpos (nq), qvel (nv), qacc_warmstart (nv), ctrl (nu), active (1)] in float32; each row of
// the output is [qpos, qvel, qacc_warmstart] after the step, or the input state unchanged
// where `active` is 0. The arithmetic is the "native" backend's: one MjData per call in
// flight, reused across rows and calls, fields set from the row (float32 -> float64) and
// `mj_step` run FRAME_SKIP times.

#include <cstdint>
#include <mutex>
#include <vector>

#include "mujoco/mujoco.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// A model copy and its idle MjData (one per call in flight: the devices of a sharded run
// call from their own threads). Created by `rdm_native_stepper_new`; never freed while a
// compiled program may still call it (the Python side keeps it for the process).
struct Stepper {
  mjModel* model;
  int frame_skip;
  // The Python bindings' default stage timer (or null): set back to null before stepping,
  // as `native._DefaultTimer.drop` does (its clock reads cost ~30 % of a hopper step).
  mjfTime default_timer;
  std::mutex lock;  // guards `idle` only, never a step
  std::vector<mjData*> idle;

  mjData* Take() {
    {
      std::lock_guard<std::mutex> guard(lock);
      if (!idle.empty()) {
        mjData* d = idle.back();
        idle.pop_back();
        return d;
      }
    }
    return mj_makeData(model);
  }
  void Put(mjData* d) {
    std::lock_guard<std::mutex> guard(lock);
    idle.push_back(d);
  }
};

ffi::Error Step(int64_t stepper_address, ffi::Buffer<ffi::F32> packed,
                ffi::ResultBuffer<ffi::F32> out) {
  auto* stepper = reinterpret_cast<Stepper*>(stepper_address);
  const mjModel* m = stepper->model;
  const int nq = m->nq, nv = m->nv, nu = m->nu;
  const int64_t in_width = nq + 2 * nv + nu + 1, out_width = nq + 2 * nv;
  auto in_dims = packed.dimensions();
  auto out_dims = out->dimensions();
  if (in_dims.size() < 1 || in_dims.back() != in_width) {
    return ffi::Error::InvalidArgument("packed physics state has the wrong minor size");
  }
  if (out_dims.size() != in_dims.size() || out_dims.back() != out_width) {
    return ffi::Error::InvalidArgument("physics output has the wrong minor size");
  }
  if (stepper->default_timer != nullptr && mjcb_time == stepper->default_timer) {
    mjcb_time = nullptr;
  }
  const int64_t rows = packed.element_count() / in_width;
  const float* x = packed.typed_data();
  float* y = out->typed_data();
  mjData* d = nullptr;
  for (int64_t r = 0; r < rows; ++r) {
    const float* row = x + r * in_width;
    float* res = y + r * out_width;
    if (row[in_width - 1] == 0.0f) {  // not active: the state comes back as it went in
      for (int64_t i = 0; i < out_width; ++i) res[i] = row[i];
      continue;
    }
    if (d == nullptr) d = stepper->Take();
    for (int i = 0; i < nq; ++i) d->qpos[i] = row[i];
    for (int i = 0; i < nv; ++i) d->qvel[i] = row[nq + i];
    for (int i = 0; i < nv; ++i) d->qacc_warmstart[i] = row[nq + nv + i];
    for (int i = 0; i < nu; ++i) d->ctrl[i] = row[nq + 2 * nv + i];
    for (int k = 0; k < stepper->frame_skip; ++k) mj_step(m, d);
    for (int i = 0; i < nq; ++i) res[i] = static_cast<float>(d->qpos[i]);
    for (int i = 0; i < nv; ++i) res[nq + i] = static_cast<float>(d->qvel[i]);
    for (int i = 0; i < nv; ++i) res[nq + nv + i] = static_cast<float>(d->qacc_warmstart[i]);
  }
  if (d != nullptr) stepper->Put(d);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RdmNativeStep, Step,
                              ffi::Ffi::Bind()
                                  .Attr<int64_t>("stepper")
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

extern "C" {

// A stepper over a copy of `model` (an mjModel*), `frame_skip` steps a row; `default_timer`
// is the bindings' timer function to turn off (or null).
void* rdm_native_stepper_new(const void* model, int frame_skip, void* default_timer) {
  auto* s = new Stepper;
  s->model = mj_copyModel(nullptr, static_cast<const mjModel*>(model));
  s->frame_skip = frame_skip;
  s->default_timer = reinterpret_cast<mjfTime>(default_timer);
  return s;
}

}  // extern "C"
