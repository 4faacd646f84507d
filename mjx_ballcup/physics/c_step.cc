// One control step of the C backend for a batch, as an XLA FFI handler: no Python, no GIL, no copies through NumPy.
//
// Per instance (its mjSTATE_INTEGRATION row in, as float64 bits): set the state, the torques (held for `substeps`
// calls), step, and compute the position and velocity stages at the new state (mj_step1), which the control law
// reads. This is the split step of the NumPy/C reference loop (mj_step1 -> law -> mj_step2), batched over
// `nthread` native threads that take instances one at a time (no fixed partition, so a slow instance does not hold
// a whole share back). Each instance slot keeps its MjData and the row it returned last: when the next call's row
// is that row bit for bit (the common case, a rollout continuing), mj_step1's stages are already in the MjData and
// the step goes straight to mj_step2; any other row is set afresh and its stages computed first. Either way the
// numbers are those of mj_step1 then mj_step2 from the row, so an instance's result depends on its own row and
// torques only, never on the batch, the thread count or the slot's history.
//
// A simulation that MuJoCo finds unstable (a bad qpos, qvel or qacc warning during the call: MuJoCo then resets
// it) comes back as NaN everywhere, the row included.
//
// Two more (MjxBallcupCStepModel, MjxBallcupCStartModel) do the same for instances that each step their own drawn
// model (mjx_ballcup.uncertainty), on per-instance copies of the model.
//
// A fifth handler (MjxBallcupCGenericStep, mjx_ballcup.physics.cstep) steps any model: float64 state rows and
// controls in, the rows after `nstep` calls of mj_step out, on the same threads.
//
// Built on first use by mjx_ballcup.physics.c_ffi (g++, jaxlib's FFI headers, the mujoco wheel's headers and
// library); the Python host (mujoco.batch through jax.pure_callback) computes the same numbers without it.

#include <atomic>
#include <condition_variable>
#include <exception>
#include <stdexcept>
#include <functional>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <unistd.h>

#include <mujoco/mujoco.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// MuJoCo's thread-local log handler (exported for this use, as mujoco.batch's and mj_loadXML's own): without it a
// MuJoCo error on one of these threads would print and end the process.
extern "C" {
MJAPI mjfLogHandler _mjPRIVATE_setTlsLogHandler(mjfLogHandler handler);
}

namespace {

struct MujocoError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// On the step's threads: an error becomes a C++ exception (caught per instance, reported as the call's error); any
// other message goes to the process's handler as before.
void StepLogHandler(const mjLogMessage* msg) {
  if (msg->level >= mjLOG_ERROR) {
    throw MujocoError(std::string(msg->subject) + (msg->body ? std::string("\n") + msg->body : std::string()));
  }
  mjfLogHandler mine = _mjPRIVATE_setTlsLogHandler(nullptr);
  mju_warning("%s", msg->subject);
  _mjPRIVATE_setTlsLogHandler(mine);
}

// Installs StepLogHandler on the calling thread for the scope's lifetime.
struct ScopedLogHandler {
  mjfLogHandler previous;
  ScopedLogHandler() : previous(_mjPRIVATE_setTlsLogHandler(StepLogHandler)) {}
  ~ScopedLogHandler() { _mjPRIVATE_setTlsLogHandler(previous); }
};

constexpr int kSig = mjSTATE_INTEGRATION;

// Native worker threads that live as long as the process: a call hands them one job and waits (the calling XLA
// thread does no physics itself), as mujoco.batch's pool does.
class Pool {
 public:
  explicit Pool(int n) {
    for (int t = 0; t < n; ++t) threads_.emplace_back([this] { Loop(); });
  }
  int size() const { return static_cast<int>(threads_.size()); }
  // Runs job on every pool thread and on the calling thread; returns when all are done.
  void Run(const std::function<void()>& job) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      job_ = &job;
      pending_ = size();
      ++generation_;
    }
    cv_.notify_all();
    {
      ScopedLogHandler log;
      job();
    }
    std::unique_lock<std::mutex> lock(mu_);
    done_.wait(lock, [this] { return pending_ == 0; });
    job_ = nullptr;
  }

 private:
  void Loop() {
    ScopedLogHandler log;
    int64_t seen = 0;
    for (;;) {
      const std::function<void()>* job;
      {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait(lock, [&] { return generation_ != seen; });
        seen = generation_;
        job = job_;
      }
      (*job)();
      std::lock_guard<std::mutex> lock(mu_);
      if (--pending_ == 0) done_.notify_one();
    }
  }
  std::vector<std::thread> threads_;
  std::mutex mu_;
  std::condition_variable cv_, done_;
  const std::function<void()>* job_ = nullptr;
  int pending_ = 0;
  int64_t generation_ = 0;
};

// One pool per thread count, never destroyed (its threads outlive every call). A forked child has none of its
// parent's threads: it makes its own.
Pool* PoolOf(int n) {
  static std::mutex mu;
  static auto* pools = new std::map<std::pair<pid_t, int>, Pool*>();
  std::lock_guard<std::mutex> lock(mu);
  auto key = std::make_pair(getpid(), n);
  auto it = pools->find(key);
  if (it == pools->end()) it = pools->emplace(key, new Pool(n)).first;
  return it->second;
}

struct Slot {
  mjData* d = nullptr;
  std::vector<double> row;  // the row this slot returned last (empty: none)
  mjModel* own = nullptr;  // the drawn model's handlers: this instance's copy of the model, its values
  std::vector<float> values;
};

struct Host {
  const mjModel* m;
  int nstate;
  std::vector<Slot> slots;
  std::mutex mu;  // one call at a time per model
  explicit Host(const mjModel* model) : m(model), nstate(mj_stateSize(model, kSig)) {}
  ~Host() {
    for (Slot& s : slots) {
      if (s.d) mj_deleteData(s.d);
      if (s.own) mj_deleteModel(s.own);
    }
  }
};

std::mutex hosts_mu;
std::map<std::pair<const mjModel*, int>, std::unique_ptr<Host>>& Hosts() {
  static auto* hosts = new std::map<std::pair<const mjModel*, int>, std::unique_ptr<Host>>();
  return *hosts;
}

// Models by a key of their content (a hash of the compiled model, mjx_ballcup.physics.c_ffi.model_key): a compiled
// program names its model by that key, never by an address, so a program loaded from JAX's persistent cache in
// another process finds that process's copy of the same model, or fails with an error naming the key.
std::mutex models_mu;
std::map<int64_t, const mjModel*>& Models() {
  static auto* models = new std::map<int64_t, const mjModel*>();
  return *models;
}

const mjModel* ModelFor(int64_t key) {
  std::lock_guard<std::mutex> lock(models_mu);
  auto it = Models().find(key);
  return it == Models().end() ? nullptr : it->second;
}

// The task's step and the generic step (any model, mjx_ballcup.physics.cstep) keep their slots apart: a generic call
// would leave a slot's mjData away from the row the task step expects to continue from.
// The drawn model's handlers keep theirs apart too: a slot's stages depend on its model's numbers.
enum Kind { kTask = 0, kGeneric = 1, kTaskModel = 2 };

Host* HostFor(const mjModel* m, Kind kind = kTask) {
  std::lock_guard<std::mutex> lock(hosts_mu);
  auto& hosts = Hosts();
  auto key = std::make_pair(m, static_cast<int>(kind));
  auto it = hosts.find(key);
  if (it == hosts.end()) it = hosts.emplace(key, std::make_unique<Host>(m)).first;
  return it->second.get();
}

constexpr int kBad[] = {mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC};

void ClearBad(mjData* d) {
  for (int w : kBad) d->warning[w].number = 0;
}

bool AnyBad(const mjData* d) {
  for (int w : kBad) {
    if (d->warning[w].number) return true;
  }
  return false;
}

struct Out {
  uint32_t* bits;
  float *time, *qpos, *qvel, *site_xpos, *site_xmat, *cdof, *cdof_dot, *cvel, *subtree_com, *mass, *bias;
};

void WriteOut(const mjModel* m, Slot& s, int nstate, int site, const Out& o, int64_t i);

void StepOne(const mjModel* m, Slot& s, int nstate, const double* row, const float* tau, int substeps, int site,
             const Out& o, int64_t i) {
  mjData* d = s.d;
  bool same = s.row.size() == static_cast<size_t>(nstate) && std::memcmp(s.row.data(), row, nstate * 8) == 0;
  ClearBad(d);  // counted afresh: MuJoCo's reset after an instability may clear the counts it had
  if (!same) {
    mj_setState(m, d, row, kSig);
    mj_step1(m, d);
  }
  for (int j = 0; j < m->nu; ++j) d->ctrl[j] = static_cast<double>(tau[j]);
  mj_step2(m, d);
  for (int k = 1; k < substeps; ++k) mj_step(m, d);
  mj_step1(m, d);
  WriteOut(m, s, nstate, site, o, i);
}

// The start of a rollout: the integration state zero but for the time, qpos, qvel and the solver's warm start (the
// task's start state, float32 from JAX), and the position and velocity stages there (mj_step1's), as the Python
// host's mujoco.batch forward to mjSTAGE_VEL computes them; the slot then holds that row, so the first step goes
// straight to mj_step2.
void StartOne(const mjModel* m, Slot& s, int nstate, float time, const float* qpos, const float* qvel,
              const float* warm, int site, const Out& o, int64_t i) {
  mjData* d = s.d;
  ClearBad(d);
  std::vector<double> zero(nstate, 0.0);
  mj_setState(m, d, zero.data(), kSig);
  d->time = static_cast<double>(time);
  for (int k = 0; k < m->nq; ++k) d->qpos[k] = static_cast<double>(qpos[k]);
  for (int k = 0; k < m->nv; ++k) d->qvel[k] = static_cast<double>(qvel[k]);
  for (int k = 0; k < m->nv; ++k) d->qacc_warmstart[k] = static_cast<double>(warm[k]);
  mj_step1(m, d);
  WriteOut(m, s, nstate, site, o, i);
}

void WriteOut(const mjModel* m, Slot& s, int nstate, int site, const Out& o, int64_t i) {
  mjData* d = s.d;
  int nq = m->nq, nv = m->nv;
  double* out_row = reinterpret_cast<double*>(o.bits + i * 2 * nstate);
  mj_getState(m, d, out_row, kSig);
  bool bad = AnyBad(d);
  if (bad) {
    for (int k = 0; k < nstate; ++k) out_row[k] = std::numeric_limits<double>::quiet_NaN();
    s.row.clear();
  } else {
    s.row.assign(out_row, out_row + nstate);
  }
  const float nan = std::numeric_limits<float>::quiet_NaN();
  auto put = [bad, nan](float* dst, const mjtNum* src, int n) {
    for (int k = 0; k < n; ++k) dst[k] = bad ? nan : static_cast<float>(src[k]);
  };
  put(o.time + i, &d->time, 1);
  put(o.qpos + i * nq, d->qpos, nq);
  put(o.qvel + i * nv, d->qvel, nv);
  put(o.site_xpos + i * 3 * m->nsite, d->site_xpos, 3 * m->nsite);
  put(o.site_xmat + i * 9, d->site_xmat + 9 * site, 9);
  put(o.cdof + i * 6 * nv, d->cdof, 6 * nv);
  put(o.cdof_dot + i * 6 * nv, d->cdof_dot, 6 * nv);
  put(o.cvel + i * 6 * m->nbody, d->cvel, 6 * m->nbody);
  put(o.subtree_com + i * 3 * m->nbody, d->subtree_com, 3 * m->nbody);
  put(o.mass + i * m->nC, d->M, m->nC);
  float* b = o.bias + i * nv;
  for (int k = 0; k < nv; ++k) b[k] = bad ? nan : static_cast<float>(d->qfrc_bias[k] - d->qfrc_passive[k]);
}

// A slot whose step failed part-way: its mjData (its arena's stack included) is made afresh at the next call.
void Discard(Slot& s) {
  if (s.d) mj_deleteData(s.d);
  s.d = nullptr;
  s.row.clear();
}

// Runs one(i) for every instance of the batch on the pool's threads, each slot's mjData made first; the first
// failure (a MuJoCo error raised as an exception by the Python bindings' handler) is returned, its slot discarded.
ffi::Error RunBatch(const mjModel* m, Host* host, int64_t n, int64_t nthread,
                    const std::function<void(int64_t)>& one) {
  if (static_cast<int64_t>(host->slots.size()) < n) host->slots.resize(n);
  for (int64_t i = 0; i < n; ++i) {
    if (!host->slots[i].d) {
      host->slots[i].d = mj_makeData(m);
      if (!host->slots[i].d) return ffi::Error::Internal("c_step: mj_makeData failed");
    }
  }
  std::atomic<int64_t> next{0};
  std::mutex error_mu;
  std::string error;
  std::function<void()> work = [&]() {
    for (int64_t i = next++; i < n; i = next++) {
      try {
        one(i);
      } catch (const std::exception& e) {
        std::lock_guard<std::mutex> lock(error_mu);
        if (error.empty()) error = "instance " + std::to_string(i) + ": " + e.what();
        Discard(host->slots[i]);
      } catch (...) {
        std::lock_guard<std::mutex> lock(error_mu);
        if (error.empty()) error = "instance " + std::to_string(i) + ": unknown error";
        Discard(host->slots[i]);
      }
    }
  };
  PoolOf(static_cast<int>(std::max<int64_t>(1, nthread)) - 1)->Run(work);
  if (!error.empty()) return ffi::Error::Internal("c_step: MuJoCo failed on " + error);
  return ffi::Error::Success();
}

#define MJX_BALLCUP_OUTS                                                                                             \
  ffi::ResultBuffer<ffi::U32> bits_out, ffi::ResultBuffer<ffi::F32> time, ffi::ResultBuffer<ffi::F32> qpos,        \
      ffi::ResultBuffer<ffi::F32> qvel, ffi::ResultBuffer<ffi::F32> site_xpos,                                      \
      ffi::ResultBuffer<ffi::F32> site_xmat, ffi::ResultBuffer<ffi::F32> cdof,                                      \
      ffi::ResultBuffer<ffi::F32> cdof_dot, ffi::ResultBuffer<ffi::F32> cvel,                                       \
      ffi::ResultBuffer<ffi::F32> subtree_com, ffi::ResultBuffer<ffi::F32> mass, ffi::ResultBuffer<ffi::F32> bias

#define MJX_BALLCUP_OUT_STRUCT                                                                                       \
  Out{bits_out->typed_data(), time->typed_data(),        qpos->typed_data(),  qvel->typed_data(),                \
      site_xpos->typed_data(), site_xmat->typed_data(),  cdof->typed_data(),  cdof_dot->typed_data(),            \
      cvel->typed_data(),      subtree_com->typed_data(), mass->typed_data(), bias->typed_data()}

// The drawn model of one instance (mjx_ballcup.uncertainty.values): the string's length (the upper limit of tendon
// `tendon`), the ball's mass (body `ball`, its inertia scaled with it), the string's invweight0 at that mass and the
// damping of dofs 0 .. ndamping - 1, (nfriction > 0) the dry friction (frictionloss) of dofs 0 .. nfriction - 1 and
// (ncup = 4) the cup's radius: the factor of its walls' radial positions (the geoms of body `cup` named cup_wall*)
// and the cup body's principal inertia, written into the slot's own copy of the model with the constants mj_setConst derives from the ball's mass (subtree
// masses, the ball's invweight0 and dof_M0). A slot whose numbers change forgets its row, so its stages are computed
// afresh under the new model.
struct Drawn {
  int tendon, ball, ndamping, nfriction, cup, ncup;
  int count() const { return 3 + ndamping + nfriction + ncup; }
};

bool IsCupWall(const mjModel* m, int g, int cup) {
  const char* name = mj_id2name(m, mjOBJ_GEOM, g);
  return m->geom_bodyid[g] == cup && name && std::strncmp(name, "cup_wall", 8) == 0;
}

const mjModel* ApplyDrawn(const mjModel* base, Slot& s, const float* v, const Drawn& f) {
  int nv = f.count();
  if (!s.own) {
    s.own = mj_copyModel(nullptr, base);
    if (!s.own) throw MujocoError("mj_copyModel failed");
    s.values.clear();
  }
  if (s.values.size() == static_cast<size_t>(nv) && std::memcmp(s.values.data(), v, nv * sizeof(float)) == 0) {
    return s.own;
  }
  mjModel* m = s.own;
  m->tendon_range[2 * f.tendon + 1] = static_cast<double>(v[0]);
  double scale = static_cast<double>(v[1]) / base->body_mass[f.ball];
  double added = static_cast<double>(v[1]) - base->body_mass[f.ball];
  m->body_mass[f.ball] = static_cast<double>(v[1]);
  // the subtree masses C MuJoCo's com-based dynamics read (mj_comPos), the ball's body and its ancestors'
  for (int b = f.ball;; b = base->body_parentid[b]) {
    m->body_subtreemass[b] = base->body_subtreemass[b] + added;
    if (b == 0) break;
  }
  for (int k = 0; k < 3; ++k) m->body_inertia[3 * f.ball + k] = base->body_inertia[3 * f.ball + k] * scale;
  // and the constants mj_setConst derives from the ball's mass (mjx_ballcup.uncertainty.mjx_model writes the same)
  for (int k = 0; k < 2; ++k) m->body_invweight0[2 * f.ball + k] = base->body_invweight0[2 * f.ball + k] / scale;
  for (int j = base->body_dofadr[f.ball]; j < base->body_dofadr[f.ball] + base->body_dofnum[f.ball]; ++j) {
    m->dof_invweight0[j] = base->dof_invweight0[j] / scale;
    m->dof_M0[j] = base->dof_M0[j] * scale;
  }
  m->tendon_invweight0[f.tendon] = static_cast<double>(v[2]);
  for (int j = 0; j < f.ndamping; ++j) m->dof_damping[j] = static_cast<double>(v[3 + j]);
  for (int j = 0; j < m->nv; ++j) {  // the rest the base model's (a slot's copy may hold an earlier call's draws)
    m->dof_frictionloss[j] = j < f.nfriction ? static_cast<double>(v[3 + f.ndamping + j]) : base->dof_frictionloss[j];
  }
  const float* cup = v + 3 + f.ndamping + f.nfriction;  // the walls' factor and the inertia, or the base model's
  for (int g = 0; g < m->ngeom; ++g) {
    if (!IsCupWall(base, g, f.cup)) continue;
    for (int k = 0; k < 2; ++k) m->geom_pos[3 * g + k] = base->geom_pos[3 * g + k] * (f.ncup ? cup[0] : 1.0);
  }
  for (int k = 0; k < 3; ++k) {
    m->body_inertia[3 * f.cup + k] = f.ncup ? static_cast<double>(cup[1 + k]) : base->body_inertia[3 * f.cup + k];
  }
  s.values.assign(v, v + nv);
  s.row.clear();
  return m;
}

// Which model instance i steps: the registered one, or (the drawn model's handlers) its slot's own copy.
using ModelOf = std::function<const mjModel*(int64_t i, Slot& s)>;

// The task's control step of a batch (its inputs checked first), each instance on model_of's model.
ffi::Error StepBatch(const mjModel* m, Host* host, ffi::Buffer<ffi::U32>& bits, ffi::Buffer<ffi::F32>& tau,
                     const Out& o, int64_t substeps, int64_t site, int64_t nthread,
                     const std::function<ffi::Error(int64_t n)>& check, const ModelOf& model_of) {
  int nstate = host->nstate;
  if (bits.element_count() % (2 * nstate) != 0 || tau.element_count() % m->nu != 0) {
    return ffi::Error::InvalidArgument("c_step: the state rows or the torques do not match the model");
  }
  int64_t n = bits.element_count() / (2 * nstate);
  if (static_cast<int64_t>(tau.element_count() / m->nu) != n) {
    return ffi::Error::InvalidArgument("c_step: as many torque rows as state rows are needed");
  }
  if (substeps < 1 || site < 0 || site >= m->nsite) return ffi::Error::InvalidArgument("c_step: bad substeps or site");
  ffi::Error bad = check(n);
  if (bad.failure()) return bad;
  std::lock_guard<std::mutex> lock(host->mu);
  const double* rows = reinterpret_cast<const double*>(bits.typed_data());
  const float* taus = tau.typed_data();
  return RunBatch(m, host, n, nthread, [&](int64_t i) {
    Slot& s = host->slots[i];
    StepOne(model_of(i, s), s, nstate, rows + i * nstate, taus + i * m->nu, static_cast<int>(substeps),
            static_cast<int>(site), o, i);
  });
}

// The start of a batch's rollouts (inputs checked first), each instance on model_of's model.
ffi::Error StartBatch(const mjModel* m, Host* host, ffi::Buffer<ffi::F32>& t, ffi::Buffer<ffi::F32>& q,
                      ffi::Buffer<ffi::F32>& v, ffi::Buffer<ffi::F32>& warm, const Out& o, int64_t site,
                      int64_t nthread, const std::function<ffi::Error(int64_t n)>& check, const ModelOf& model_of) {
  int64_t n = t.element_count();
  if (static_cast<int64_t>(q.element_count()) != n * m->nq || static_cast<int64_t>(v.element_count()) != n * m->nv ||
      static_cast<int64_t>(warm.element_count()) != n * m->nv) {
    return ffi::Error::InvalidArgument("c_start: the start states do not match the model");
  }
  if (site < 0 || site >= m->nsite) return ffi::Error::InvalidArgument("c_start: bad site");
  ffi::Error bad = check(n);
  if (bad.failure()) return bad;
  std::lock_guard<std::mutex> lock(host->mu);
  const float *ts = t.typed_data(), *qs = q.typed_data(), *vs = v.typed_data(), *ws = warm.typed_data();
  return RunBatch(m, host, n, nthread, [&](int64_t i) {
    Slot& s = host->slots[i];
    StartOne(model_of(i, s), s, host->nstate, ts[i], qs + i * m->nq, vs + i * m->nv, ws + i * m->nv,
             static_cast<int>(site), o, i);
  });
}

ffi::Error NoCheck(int64_t) { return ffi::Error::Success(); }

ffi::Error StepImpl(ffi::Buffer<ffi::U32> bits, ffi::Buffer<ffi::F32> tau, MJX_BALLCUP_OUTS, int64_t model,
                    int64_t substeps, int64_t site, int64_t nthread) {
  const mjModel* m = ModelFor(model);
  if (!m) return ffi::Error::InvalidArgument("c_step: no model registered under key " + std::to_string(model));
  return StepBatch(m, HostFor(m), bits, tau, MJX_BALLCUP_OUT_STRUCT, substeps, site, nthread, NoCheck,
                   [m](int64_t, Slot&) { return m; });
}

ffi::Error StartImpl(ffi::Buffer<ffi::F32> t, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> v,
                     ffi::Buffer<ffi::F32> warm, MJX_BALLCUP_OUTS, int64_t model, int64_t site, int64_t nthread) {
  const mjModel* m = ModelFor(model);
  if (!m) return ffi::Error::InvalidArgument("c_start: no model registered under key " + std::to_string(model));
  return StartBatch(m, HostFor(m), t, q, v, warm, MJX_BALLCUP_OUT_STRUCT, site, nthread, NoCheck,
                    [m](int64_t, Slot&) { return m; });
}

ffi::Error CheckDrawn(const mjModel* m, ffi::Buffer<ffi::F32>& values, int64_t n, const Drawn& f) {
  if (f.tendon < 0 || f.tendon >= m->ntendon || f.ball < 0 || f.ball >= m->nbody || f.ndamping < 0 ||
      f.ndamping > m->nv || f.nfriction < 0 || f.nfriction > m->nv || f.cup < 0 || f.cup >= m->nbody ||
      (f.ncup != 0 && f.ncup != 4)) {
    return ffi::Error::InvalidArgument(
        "c_step: the drawn model's tendon, bodies, damping, friction or cup count is not the model's");
  }
  if (static_cast<int64_t>(values.element_count()) != n * f.count()) {
    return ffi::Error::InvalidArgument(
        "c_step: one row of 3 + ndamping + nfriction + ncup drawn numbers per instance is needed");
  }
  return ffi::Error::Success();
}

ffi::Error StepModelImpl(ffi::Buffer<ffi::U32> bits, ffi::Buffer<ffi::F32> tau, ffi::Buffer<ffi::F32> values,
                         MJX_BALLCUP_OUTS, int64_t model, int64_t substeps, int64_t site, int64_t nthread,
                         int64_t tendon, int64_t ball, int64_t ndamping, int64_t nfriction, int64_t cup,
                         int64_t ncup) {
  const mjModel* m = ModelFor(model);
  if (!m) return ffi::Error::InvalidArgument("c_step: no model registered under key " + std::to_string(model));
  Drawn f{static_cast<int>(tendon),    static_cast<int>(ball), static_cast<int>(ndamping),
          static_cast<int>(nfriction), static_cast<int>(cup),  static_cast<int>(ncup)};
  const float* vs = values.typed_data();
  return StepBatch(m, HostFor(m, kTaskModel), bits, tau, MJX_BALLCUP_OUT_STRUCT, substeps, site, nthread,
                   [&](int64_t k) { return CheckDrawn(m, values, k, f); },
                   [&](int64_t i, Slot& s) { return ApplyDrawn(m, s, vs + i * f.count(), f); });
}

ffi::Error StartModelImpl(ffi::Buffer<ffi::F32> t, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> v,
                          ffi::Buffer<ffi::F32> warm, ffi::Buffer<ffi::F32> values, MJX_BALLCUP_OUTS, int64_t model,
                          int64_t site, int64_t nthread, int64_t tendon, int64_t ball, int64_t ndamping,
                          int64_t nfriction, int64_t cup, int64_t ncup) {
  const mjModel* m = ModelFor(model);
  if (!m) return ffi::Error::InvalidArgument("c_start: no model registered under key " + std::to_string(model));
  Drawn f{static_cast<int>(tendon),    static_cast<int>(ball), static_cast<int>(ndamping),
          static_cast<int>(nfriction), static_cast<int>(cup),  static_cast<int>(ncup)};
  const float* vs = values.typed_data();
  return StartBatch(m, HostFor(m, kTaskModel), t, q, v, warm, MJX_BALLCUP_OUT_STRUCT, site, nthread,
                    [&](int64_t k) { return CheckDrawn(m, values, k, f); },
                    [&](int64_t i, Slot& s) { return ApplyDrawn(m, s, vs + i * f.count(), f); });
}

// The generic step of one instance: its row set afresh (no stages are carried between calls: a row holds all that
// mj_step needs), the controls, `nstep` calls of mj_step, the row after; NaN where MuJoCo found it unstable.
void GenericOne(const mjModel* m, Slot& s, int nstate, const double* row, const double* ctrl, int nstep,
                double* out) {
  mjData* d = s.d;
  ClearBad(d);
  mj_setState(m, d, row, kSig);
  for (int j = 0; j < m->nu; ++j) d->ctrl[j] = ctrl[j];
  for (int k = 0; k < nstep; ++k) mj_step(m, d);
  mj_getState(m, d, out, kSig);
  if (AnyBad(d)) {
    for (int k = 0; k < nstate; ++k) out[k] = std::numeric_limits<double>::quiet_NaN();
  }
}

ffi::Error GenericImpl(ffi::Buffer<ffi::F64> state, ffi::Buffer<ffi::F64> ctrl, ffi::ResultBuffer<ffi::F64> out,
                       int64_t model, int64_t nstep, int64_t nthread) {
  const mjModel* m = ModelFor(model);
  if (!m) return ffi::Error::InvalidArgument("cstep: no model registered under key " + std::to_string(model));
  Host* host = HostFor(m, kGeneric);
  int nstate = host->nstate;
  if (nstate == 0 || state.element_count() % nstate != 0) {
    return ffi::Error::InvalidArgument("cstep: the state rows do not match the model");
  }
  int64_t n = state.element_count() / nstate;
  if (static_cast<int64_t>(ctrl.element_count()) != n * m->nu) {
    return ffi::Error::InvalidArgument("cstep: one control row of nu numbers per state row is needed");
  }
  if (nstep < 1) return ffi::Error::InvalidArgument("cstep: nstep must be at least 1");
  std::lock_guard<std::mutex> lock(host->mu);
  const double *rows = state.typed_data(), *ctrls = ctrl.typed_data();
  double* outs = out->typed_data();
  return RunBatch(m, host, n, nthread, [&](int64_t i) {
    GenericOne(m, host->slots[i], nstate, rows + i * nstate, ctrls + i * m->nu, static_cast<int>(nstep),
               outs + i * nstate);
  });
}

}  // namespace

// What the task's two handlers return: the state rows (uint32 bits of float64) and the 11 float32 outputs of struct Out.
#define MJX_BALLCUP_RETS                                                                                             \
  Ret<ffi::Buffer<ffi::U32>>()                                                                                       \
      .Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()                        \
      .Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()                        \
      .Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()                        \
      .Ret<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxBallcupCStep, StepImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .MJX_BALLCUP_RETS
                                  .Attr<int64_t>("model")  // the model's key (MjxBallcupCRegisterModel)
                                  .Attr<int64_t>("substeps")
                                  .Attr<int64_t>("site")
                                  .Attr<int64_t>("nthread"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxBallcupCStart, StartImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // time (B,)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // qpos (B, nq)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // qvel (B, nv)
                                  .Arg<ffi::Buffer<ffi::F32>>()  // qacc_warmstart (B, nv)
                                  .MJX_BALLCUP_RETS
                                  .Attr<int64_t>("model")
                                  .Attr<int64_t>("site")
                                  .Attr<int64_t>("nthread"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxBallcupCStepModel, StepModelImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // the drawn model's numbers (B, 3 + ndamping + nfriction + ncup)
                                  .MJX_BALLCUP_RETS
                                  .Attr<int64_t>("model")
                                  .Attr<int64_t>("substeps")
                                  .Attr<int64_t>("site")
                                  .Attr<int64_t>("nthread")
                                  .Attr<int64_t>("tendon")
                                  .Attr<int64_t>("ball")
                                  .Attr<int64_t>("ndamping")
                                  .Attr<int64_t>("nfriction")
                                  .Attr<int64_t>("cup")
                                  .Attr<int64_t>("ncup"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxBallcupCStartModel, StartModelImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // the drawn model's numbers (B, 3 + ndamping + nfriction + ncup)
                                  .MJX_BALLCUP_RETS
                                  .Attr<int64_t>("model")
                                  .Attr<int64_t>("site")
                                  .Attr<int64_t>("nthread")
                                  .Attr<int64_t>("tendon")
                                  .Attr<int64_t>("ball")
                                  .Attr<int64_t>("ndamping")
                                  .Attr<int64_t>("nfriction")
                                  .Attr<int64_t>("cup")
                                  .Attr<int64_t>("ncup"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxBallcupCGenericStep, GenericImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // mjSTATE_INTEGRATION rows (B, nstate)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // controls (B, nu)
                                  .Ret<ffi::Buffer<ffi::F64>>()  // the rows after nstep calls of mj_step
                                  .Attr<int64_t>("model")
                                  .Attr<int64_t>("nstep")
                                  .Attr<int64_t>("nthread"));

// Registers model m under key (the caller keeps m alive for the process's lifetime). Returns 0, or 1 where the key
// already names another model.
extern "C" int MjxBallcupCRegisterModel(int64_t key, const mjModel* m) {
  std::lock_guard<std::mutex> lock(models_mu);
  auto it = Models().find(key);
  if (it != Models().end()) return it->second == m ? 0 : 1;
  Models().emplace(key, m);
  return 0;
}
