// Python bindings of the fwfs_rt C++ core (module fwfs_rt._core).
//
// Arrays cross the boundary without copies. Every array argument of every function and
// method goes through one check, checked<T>() below, BEFORE any work: a numpy array of
// exactly the dtype T (native byte order), C-contiguous and aligned, of exactly the shape
// the object's own sizes give (and writeable for outputs); anything else raises
// ValueError naming the argument, the expected shape and dtype and what was given. Nothing
// is converted silently (an `out=` converted to a copy would be lost). The pure-Python
// layer (fwfs_rt.sensor, ...) converts user input and gives user-level errors; these
// checks make a direct call of the extension unable to crash (tests/test_bindings_sizes.py
// calls every method of every class with wrong sizes, dtypes and strides). The GIL is
// released while the core computes. std::invalid_argument becomes ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <chrono>
#include <complex>
#include <optional>
#include <string>
#include <vector>

#include "fwfs/fwfs.hpp"

namespace py = pybind11;

namespace {

/// Per-call wall times [ns] of `calls` runs of f, timed in C++ (GIL released): the
/// latency a C++ caller sees, without the Python layer.
template <class F>
py::array_t<std::int64_t> time_calls(int calls, F&& f) {
  if (calls < 1 || calls > 10'000'000) throw std::invalid_argument("calls: must be in [1, 10^7]");
  std::vector<std::int64_t> ns(static_cast<std::size_t>(calls));
  {
    py::gil_scoped_release release;
    for (auto& t : ns) {
      const auto t0 = std::chrono::steady_clock::now();
      f();
      t = std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - t0).count();
    }
  }
  py::array_t<std::int64_t> out(calls);
  std::copy(ns.begin(), ns.end(), out.mutable_data());
  return out;
}

template <class T>
using Arr = py::array_t<T, py::array::c_style>;
using CArr = py::array_t<std::complex<double>, py::array::c_style>;
using Shape = std::vector<py::ssize_t>;

std::string shape_text(const Shape& shape) {
  std::string s = "(";
  for (std::size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + (shape.size() == 1 ? ",)" : ")");
}

enum class Access { Read, Write };

/// The one boundary check of an array argument `name`: a numpy array of exactly dtype T
/// (native order), C-contiguous, aligned, of exactly `shape`, writeable when `access` is
/// Write. Returns its data; otherwise throws std::invalid_argument (ValueError) naming
/// the argument, what is expected and what was given.
template <class T>
T* checked(const py::handle& o, const Shape& shape, const char* name, Access access = Access::Read) {
  const std::string want = std::string(name) + ": expected a C-contiguous " +
                           std::string(py::str(py::dtype::of<T>())) + " array of shape " + shape_text(shape);
  if (!py::isinstance<py::array>(o))
    throw std::invalid_argument(want + ", got " + std::string(py::str(o.get_type().attr("__name__"))));
  const auto a = py::reinterpret_borrow<py::array>(o);
  const Shape got(a.shape(), a.shape() + a.ndim());
  if (got != shape) throw std::invalid_argument(want + ", got shape " + shape_text(got));
  if (!py::array_t<T>::check_(a))
    throw std::invalid_argument(want + ", got dtype " + std::string(py::str(a.dtype())));
  if (!(a.flags() & py::array::c_style)) throw std::invalid_argument(want + ", got a non-contiguous array");
  if (!(a.flags() & py::detail::npy_api::NPY_ARRAY_ALIGNED_))
    throw std::invalid_argument(want + ", got an unaligned array");
  if (access == Access::Write && !a.writeable())
    throw std::invalid_argument(want + " (written in place), got a read-only array");
  return static_cast<T*>(const_cast<void*>(a.data()));
}

/// Refuses an output `out_name` whose memory overlaps an input's (the call would read
/// what it writes): std::invalid_argument (ValueError) naming both. Call after checked()
/// (every argument is then a C-contiguous array, or None: skipped).
void separate(const py::handle& out, const char* out_name,
              std::initializer_list<std::pair<py::handle, const char*>> inputs) {
  if (out.is_none()) return;
  const auto o = py::reinterpret_borrow<py::array>(out);
  const char* a0 = static_cast<const char*>(o.data());
  const char* a1 = a0 + o.nbytes();
  for (const auto& [h, name] : inputs) {
    if (h.is_none()) continue;
    const auto in = py::reinterpret_borrow<py::array>(h);
    const char* b0 = static_cast<const char*>(in.data());
    const char* b1 = b0 + in.nbytes();
    if (a0 < b1 && b0 < a1)
      throw std::invalid_argument(std::string(out_name) + ": shares memory with " + name +
                                  "; expected an output array separate from the inputs (" + out_name + " aliases " +
                                  name + ")");
  }
}

/// checked() of an optional argument: nullptr for None.
template <class T>
T* checked_or_null(const py::handle& o, const Shape& shape, const char* name, Access access = Access::Read) {
  return o.is_none() ? nullptr : checked<T>(o, shape, name, access);
}

Shape square(py::ssize_t n) { return {n, n}; }
Shape vec(py::ssize_t n) { return {n}; }

/// The size n of a square array (n >= 2) that sets an object's own size (a pupil); its
/// dtype and layout are then checked by checked<T>().
template <class T>
int square_size(const py::handle& o, const char* name) {
  const std::string want = std::string(name) + ": expected a square C-contiguous " +
                           std::string(py::str(py::dtype::of<T>())) + " array of size >= 2";
  if (!py::isinstance<py::array>(o))
    throw std::invalid_argument(want + ", got " + std::string(py::str(o.get_type().attr("__name__"))));
  const auto a = py::reinterpret_borrow<py::array>(o);
  if (a.ndim() != 2 || a.shape(0) != a.shape(1) || a.shape(0) < 2)
    throw std::invalid_argument(want + ", got shape " + shape_text(Shape(a.shape(), a.shape() + a.ndim())));
  checked<T>(o, square(a.shape(0)), name);
  return static_cast<int>(a.shape(0));
}

std::vector<std::complex<double>> to_vector(const py::handle& a, int n, const char* name) {
  const auto* p = checked<std::complex<double>>(a, square(n), name);
  return {p, p + static_cast<std::size_t>(n) * n};
}

fwfs::Planner planner_from(const std::string& s) {
  if (s == "estimate") return fwfs::Planner::Estimate;
  if (s == "measure") return fwfs::Planner::Measure;
  if (s == "patient") return fwfs::Planner::Patient;
  if (s == "exhaustive") return fwfs::Planner::Exhaustive;
  throw std::invalid_argument("planner: expected 'estimate', 'measure', 'patient' or 'exhaustive', got '" + s + "'");
}

py::tuple sample_py(const fwfs::MaskSpec& set, int n, double radius, int points) {
  fwfs::MaskSet s;
  {
    py::gil_scoped_release release;
    s = fwfs::sample(set, n, radius, points);
  }
  py::list masks;
  for (auto& m : s.masks) {
    CArr a({n, n});
    std::copy(m.begin(), m.end(), a.mutable_data());
    masks.append(a);
  }
  return py::make_tuple(masks, s.weights);
}

template <class T>
void bind_sensor(py::module_& m, const char* name) {
  using S = fwfs::Sensor<T>;
  py::class_<S>(m, name, "Fourier-type sensor model (see fwfs/sensor.hpp); use fwfs_rt.Sensor.")
      .def(py::init([](const py::object& pupil, const std::vector<py::object>& masks,
                       const std::vector<double>& weights, const py::object& pixel_weights, int threads,
                       const std::string& planner, const std::string& wisdom_file, bool prune) {
             const int n = square_size<T>(pupil, "pupil");
             const T* pp = checked<T>(pupil, square(n), "pupil");
             fwfs::MaskSet sm;
             sm.n = n;
             for (const auto& a : masks) sm.masks.push_back(to_vector(a, n, "masks"));
             sm.weights = weights;
             const T* pw = checked_or_null<T>(pixel_weights, square(n), "pixel_weights");
             fwfs::FftOptions opt;
             opt.threads = threads;
             opt.planner = planner_from(planner);
             opt.wisdom_file = wisdom_file;
             opt.prune = prune;
             py::gil_scoped_release release;
             return new S(n, pp, sm, pw, opt);
           }),
           py::arg("pupil"), py::arg("masks"), py::arg("weights"), py::arg("pixel_weights") = py::none(),
           py::arg("threads") = 1, py::arg("planner") = "measure", py::arg("wisdom_file") = "",
           py::arg("prune") = true)
      .def_property_readonly("n", &S::n)
      .def_property_readonly("channels", &S::channels)
      .def_property_readonly("fft_description", &S::fft_description)
      .def_property_readonly("fft_may_allocate", &S::fft_may_allocate)
      .def("time_fft_calls",
           [](const S& s, int calls, int forward, int backward) {
             fwfs::AlignedBuffer<std::complex<T>> buf(static_cast<std::size_t>(s.n()) * s.n());
             return time_calls(calls, [&] {
               for (int i = 0; i < forward; ++i) s.fft().forward(buf.data());
               for (int i = 0; i < backward; ++i) s.fft().backward(buf.data());
             });
           },
           py::arg("calls"), py::arg("forward"), py::arg("backward"),
           "Per-call wall time [ns] of `forward` + `backward` full transforms with this sensor's own "
           "plans, timed in C++ (the FFT-only floor of its operators).")
      .def("intensity",
           [](S& s, const py::object& phi, const py::object& out) {
             const T* p = checked<T>(phi, square(s.n()), "phi");
             T* o = checked<T>(out, square(s.n()), "out", Access::Write);
             separate(out, "out", {{phi, "phi"}});
             py::gil_scoped_release release;
             s.intensity(p, o);
           },
           py::arg("phi"), py::arg("out"))
      .def("derivative",
           [](S& s, const py::object& phi, const py::object& h, const py::object& out) {
             const T* p = checked<T>(phi, square(s.n()), "phi");
             const T* hp = checked<T>(h, square(s.n()), "h");
             T* o = checked<T>(out, square(s.n()), "out", Access::Write);
             separate(out, "out", {{phi, "phi"}, {h, "h"}});
             py::gil_scoped_release release;
             s.derivative(p, hp, o);
           },
           py::arg("phi"), py::arg("h"), py::arg("out"))
      .def("adjoint",
           [](S& s, const py::object& phi, const py::object& r, const py::object& out) {
             const T* p = checked<T>(phi, square(s.n()), "phi");
             const T* rp = checked<T>(r, square(s.n()), "r");
             T* o = checked<T>(out, square(s.n()), "out", Access::Write);
             separate(out, "out", {{phi, "phi"}, {r, "r"}});
             py::gil_scoped_release release;
             s.adjoint(p, rp, o);
           },
           py::arg("phi"), py::arg("r"), py::arg("out"));
}

template <class T>
void bind_geometry(py::module_& m, const char* name) {
  using G = fwfs::ImageGeometry<T>;
  py::class_<G>(m, name, "Pupil-image geometry (see fwfs/geometry.hpp); use fwfs_rt.Sensor.images.")
      .def(py::init([](const py::object& pupil, const std::vector<std::pair<double, double>>& images,
                       const std::vector<double>& slope_x, const std::vector<double>& slope_y) {
             const int n = square_size<T>(pupil, "pupil");
             std::vector<fwfs::ImageOffset> off;
             for (auto [dy, dx] : images) off.push_back({dy, dx});
             return new G(n, checked<T>(pupil, square(n), "pupil"), off, slope_x, slope_y);
           }),
           py::arg("pupil"), py::arg("images"), py::arg("slope_x"), py::arg("slope_y"))
      .def_property_readonly("rows", &G::rows)
      .def_property_readonly("cols", &G::cols)
      .def_property_readonly("pupil_corner", [](const G& g) { return py::make_tuple(g.pupil_row(), g.pupil_col()); })
      .def_property_readonly("corners",
                             [](const G& g) {
                               std::vector<std::pair<int, int>> c;
                               for (auto k : g.corners()) c.emplace_back(k.row, k.col);
                               return c;
                             })
      .def_property_readonly("has_slopes", &G::has_slopes)
      .def("slopes",
           [](const G& g, const py::object& frame, const py::object& sx, const py::object& sy) {
             const Shape box{g.rows(), g.cols()};
             const T* f = checked<T>(frame, square(g.n()), "frame");
             T* x = checked<T>(sx, box, "sx", Access::Write);
             separate(sx, "sx", {{frame, "frame"}});
             T* y = checked<T>(sy, box, "sy", Access::Write);
             separate(sy, "sy", {{frame, "frame"}, {sx, "sx"}});
             py::gil_scoped_release release;
             return g.slopes(f, x, y);
           },
           py::arg("frame"), py::arg("sx"), py::arg("sy"));
}

fwfs::NopeOptions nope_options(int iterations, double alpha, const std::string& step, double fixed_step, double tau,
                               double delta, bool warm_start) {
  fwfs::NopeOptions o;
  o.iterations = iterations;
  o.alpha = alpha;
  if (step == "steepest")
    o.step = fwfs::StepRule::SteepestDescent;
  else if (step == "fixed")
    o.step = fwfs::StepRule::Fixed;
  else
    throw std::invalid_argument("step: expected 'steepest' or 'fixed', got '" + step + "'");
  o.fixed_step = fixed_step;
  o.tau = tau;
  o.delta = delta;
  o.warm_start = warm_start;
  return o;
}

/// reconstruct() and time_calls() of a NOPE solver on any model, for py::class_ `cls`:
/// `solver(self)` gives the fwfs::Nope<Model>; frames have the model's data size and
/// starts, results and the history (iterations, unknowns) its unknowns, given as arrays
/// of the shapes `data_shape` and `x_shape` return.
template <class Cls, class Solver, class DataShape, class XShape>
void def_nope_calls(Cls& cls, Solver solver, DataShape data_shape, XShape x_shape) {
  using Self = typename Cls::type;
  using N = std::remove_reference_t<decltype(solver(std::declval<Self&>()))>;
  using T = typename N::T;
  cls.def_property_readonly("has_warm_state", [solver](Self& self) { return solver(self).has_warm_state(); })
      .def("reset", [solver](Self& self) { solver(self).reset(); })
      .def("reconstruct",
           [solver, data_shape, x_shape](Self& self, const py::object& frame, const py::object& x0,
                                         const py::object& out, const py::object& history) {
             N& nope = solver(self);
             Shape hs{nope.options().iterations};
             for (auto d : x_shape(self)) hs.push_back(d);
             const T* f = checked<T>(frame, data_shape(self), "frame");
             const T* p0 = checked_or_null<T>(x0, x_shape(self), "phi0");
             T* o = checked<T>(out, x_shape(self), "out", Access::Write);
             separate(out, "out", {{frame, "frame"}, {x0, "phi0"}});
             T* h = checked_or_null<T>(history, hs, "history", Access::Write);
             separate(history, "history", {{frame, "frame"}, {x0, "phi0"}, {out, "out"}});
             fwfs::NopeReport rep;
             {
               py::gil_scoped_release release;
               rep = nope.reconstruct(f, p0, o, h);
             }
             std::vector<double> res(rep.residual_norms, rep.residual_norms + rep.residuals);
             return py::make_tuple(rep.iterations, std::string(fwfs::to_string(rep.status)), res);
           },
           py::arg("frame"), py::arg("phi0"), py::arg("out"), py::arg("history") = py::none())
      .def("time_calls",
           [solver, data_shape](Self& self, const py::object& frame, int calls) {
             N& nope = solver(self);
             const T* f = checked<T>(frame, data_shape(self), "frame");
             std::vector<T> out(nope.model().unknowns());
             return time_calls(calls, [&] { nope.reconstruct(f, nullptr, out.data()); });
           },
           py::arg("frame"), py::arg("calls"),
           "Per-call wall time [ns] of reconstruct(frame) (start as configured), timed in C++.");
}

template <class T>
void bind_nope(py::module_& m, const char* name) {
  using S = fwfs::Sensor<T>;
  using N = fwfs::Nope<S>;
  py::class_<N> cls(m, name, "NOPE on the phase-space sensor model (see fwfs/nope.hpp); use fwfs_rt.Nope.");
  cls.def(py::init([](S& sensor, int iterations, double alpha, const std::string& step, double fixed_step,
                      double tau, double delta, bool warm_start,
                      const std::vector<std::pair<py::object, double>>& bands) {
            auto o = nope_options(iterations, alpha, step, fixed_step, tau, delta, warm_start);
            const auto nn = static_cast<std::size_t>(sensor.n()) * sensor.n();
            for (const auto& [filter, weight] : bands) {
              const double* f = checked<double>(filter, square(sensor.n()), "bands");
              o.bands.push_back({{f, f + nn}, weight});
            }
            return new N(sensor, std::move(o));
          }),
          py::arg("sensor"), py::arg("iterations"), py::arg("alpha"), py::arg("step"), py::arg("fixed_step"),
          py::arg("tau"), py::arg("delta"), py::arg("warm_start"), py::arg("bands"), py::keep_alive<1, 2>());
  auto square = [](N& n) {
    const auto k = static_cast<py::ssize_t>(n.model().n());
    return std::vector<py::ssize_t>{k, k};
  };
  def_nope_calls(cls, [](N& n) -> N& { return n; }, square, square);
}

/// The calls of a model-and-solver class C (c.model: a command-space model) that set the
/// prior's centre and evaluate the model's frame: set_prior_centre(c0), frame(commands, out).
template <class T, class C>
void def_model_calls(py::class_<C>& cls) {
  cls.def("set_prior_centre",
          [](C& c, const py::object& c0) {
            c.model.set_prior_centre(checked<T>(c0, vec(static_cast<py::ssize_t>(c.model.unknowns())), "c0"));
          },
          py::arg("c0"))
      .def("frame",
           [](C& c, const py::object& commands, const py::object& out) {
             const T* x = checked<T>(commands, vec(static_cast<py::ssize_t>(c.model.unknowns())), "commands");
             T* o = checked<T>(out, square(c.model.n()), "out", Access::Write);
             separate(out, "out", {{commands, "commands"}});
             py::gil_scoped_release release;
             c.model.set_point(x);
             c.model.frame(o);
           },
           py::arg("commands"), py::arg("out"), "The model's noise-free detector frame F(c) (N, N).");
}

/// NOPE on the command-space oversampled model: the model and its solver in one object.
/// Model: fwfs::CommandModel<T> or its real-time form fwfs::FineModel<T> (fine_model.hpp).
template <class T, template <class> class Model = fwfs::CommandModel>
struct CommandNope {
  Model<T> model;
  fwfs::Nope<Model<T>> nope;
  CommandNope(const fwfs::FriedDM<T>& dm, fwfs::Sensor<T>& sensor, int bin, double prior, fwfs::NopeOptions o)
      : model(dm, sensor, bin, prior), nope(model, std::move(o)) {}
};

template <class T, template <class> class Model = fwfs::CommandModel>
void bind_command_nope(py::module_& m, const char* name, const char* doc) {
  using C = CommandNope<T, Model>;
  py::class_<C> cls(m, name, doc);
  cls.def(py::init([](const fwfs::FriedDM<T>& dm, fwfs::Sensor<T>& sensor, int bin, double prior, int iterations,
                      double alpha, const std::string& step, double fixed_step, bool warm_start) {
            auto o = nope_options(iterations, alpha, step, fixed_step, 0.0, 0.0, warm_start);
            py::gil_scoped_release release;
            return new C(dm, sensor, bin, prior, std::move(o));
          }),
          py::arg("mirror"), py::arg("sensor"), py::arg("bin"), py::arg("prior"), py::arg("iterations"),
          py::arg("alpha") = 3.0, py::arg("step") = "steepest", py::arg("fixed_step") = 1.0,
          py::arg("warm_start") = false, py::keep_alive<1, 2>(), py::keep_alive<1, 3>())
      .def_property_readonly("prior_weight", [](const C& c) { return c.model.prior_weight(); });
  def_model_calls<T>(cls);
  if constexpr (std::is_same<Model<T>, fwfs::FineModel<T>>::value)
    cls.def_property_readonly(
        "separable", [](const C& c) { return c.model.separable(); },
        "True when the optics run as separable 1-D passes (one channel, a separable mask: fine_model.hpp).");
  def_nope_calls(
      cls, [](C& c) -> fwfs::Nope<Model<T>>& { return c.nope; },
      [](C& c) {
        const auto n = static_cast<py::ssize_t>(c.model.n());
        return std::vector<py::ssize_t>{n, n};
      },
      [](C& c) { return std::vector<py::ssize_t>{static_cast<py::ssize_t>(c.model.unknowns())}; });
}

/// NOPE on the sub-pixel phase model (fwfs/subpixel_model.hpp): the model and its solver.
template <class T>
struct SubpixelNope {
  std::vector<T> fine_pupil;
  fwfs::SubpixelModel<T> model;
  fwfs::Nope<fwfs::SubpixelModel<T>> nope;
  SubpixelNope(const fwfs::FriedDM<T>& dm, const fwfs::Sensor<T>& sensor, int m, std::vector<T> chi, double prior,
               fwfs::NopeOptions o)
      : fine_pupil(std::move(chi)), model(dm, sensor, m, fine_pupil.data(), prior), nope(model, std::move(o)) {}
};

template <class T>
void bind_subpixel_nope(py::module_& m, const char* name) {
  using C = SubpixelNope<T>;
  py::class_<C> cls(m, name,
                    "NOPE on the sub-pixel phase model in command space (see fwfs/subpixel_model.hpp); use "
                    "fwfs_rt.reconstructors.SubpixelNope.");
  cls.def(py::init([](const fwfs::FriedDM<T>& dm, const fwfs::Sensor<T>& sensor, int bin, const py::object& fine_pupil,
                      double prior, int iterations, double alpha, const std::string& step, double fixed_step) {
            const auto g = static_cast<py::ssize_t>(dm.grid());
            const T* chi = checked<T>(fine_pupil, square(g), "fine_pupil");
            std::vector<T> copy(chi, chi + static_cast<std::size_t>(g) * g);
            auto o = nope_options(iterations, alpha, step, fixed_step, 0.0, 0.0, false);
            py::gil_scoped_release release;
            return new C(dm, sensor, bin, std::move(copy), prior, std::move(o));
          }),
          py::arg("mirror"), py::arg("sensor"), py::arg("bin"), py::arg("fine_pupil"), py::arg("prior"),
          py::arg("iterations"), py::arg("alpha") = 3.0, py::arg("step") = "steepest", py::arg("fixed_step") = 1.0,
          py::keep_alive<1, 2>(), py::keep_alive<1, 3>())
      .def_property_readonly("prior_weight", [](const C& c) { return c.model.prior_weight(); })
      .def_property_readonly(
          "separable", [](const C& c) { return c.model.separable(); },
          "True when the model runs as separable 1-D passes (one channel, a separable mask: subpixel_model.hpp).")
      .def_property_readonly("fft_may_allocate", [](const C& c) { return c.model.fft_may_allocate(); });
  def_model_calls<T>(cls);
  cls.def("derivative",
           [](C& c, const py::object& commands, const py::object& h, const py::object& out) {
             const auto na = static_cast<py::ssize_t>(c.model.unknowns());
             const T* x = checked<T>(commands, vec(na), "commands");
             const T* d = checked<T>(h, vec(na), "h");
             T* o = checked<T>(out, square(c.model.n()), "out", Access::Write);
             separate(out, "out", {{commands, "commands"}, {h, "h"}});
             py::gil_scoped_release release;
             c.model.set_point(x);
             return c.model.derivative(d, o);
           },
           py::arg("commands"), py::arg("h"), py::arg("out"),
           "F'(c) h into out (N, N); returns ||F'(c) h||^2 plus the prior's mu ||L h||^2.")
      .def("adjoint",
           [](C& c, const py::object& commands, const py::object& r, const py::object& out) {
             const auto na = static_cast<py::ssize_t>(c.model.unknowns());
             const T* x = checked<T>(commands, vec(na), "commands");
             const T* rr = checked<T>(r, square(c.model.n()), "r");
             T* o = checked<T>(out, vec(na), "out", Access::Write);
             separate(out, "out", {{commands, "commands"}, {r, "r"}});
             py::gil_scoped_release release;
             c.model.set_point(x);
             c.model.adjoint_on_support(rr, o);
           },
           py::arg("commands"), py::arg("r"), py::arg("out"),
           "F'(c)^* r into out (actuators), minus the prior's gradient mu L^T L (c - c0).");
  def_nope_calls(
      cls, [](C& c) -> fwfs::Nope<fwfs::SubpixelModel<T>>& { return c.nope; },
      [](C& c) {
        const auto n = static_cast<py::ssize_t>(c.model.n());
        return std::vector<py::ssize_t>{n, n};
      },
      [](C& c) { return std::vector<py::ssize_t>{static_cast<py::ssize_t>(c.model.unknowns())}; });
}

template <class T>
void bind_mirror(py::module_& m, const char* name) {
  using M = fwfs::FriedDM<T>;
  py::class_<M>(m, name, "Fried-geometry deformable mirror (see fwfs/mirror.hpp); use fwfs_rt.FriedDM.")
      .def(py::init([](int n, const py::object& pupil, const std::string& influence, std::optional<double> coupling,
                       double regularisation, const std::vector<int>& active, double shift_y, double shift_x,
                       const std::vector<int>& frozen) {
             const int g = square_size<T>(pupil, "pupil");
             const T* pp = checked<T>(pupil, square(g), "pupil");
             fwfs::MirrorOptions o;
             if (influence == "bilinear")
               o.influence = fwfs::Influence::Bilinear;
             else if (influence == "gaussian")
               o.influence = fwfs::Influence::Gaussian;
             else
               throw std::invalid_argument("influence: expected 'bilinear' or 'gaussian', got '" + influence + "'");
             if (coupling) o.coupling = *coupling;  // else the one default, MirrorOptions::coupling
             o.regularisation = regularisation;
             o.active = active;
             o.shift_y = shift_y, o.shift_x = shift_x;
             o.frozen = frozen;
             py::gil_scoped_release release;
             return new M(n, g, pp, o);
           }),
           py::arg("n"), py::arg("pupil"), py::arg("influence"), py::arg("coupling"), py::arg("regularisation"),
           py::arg("active") = std::vector<int>{}, py::arg("shift_y") = 0.0, py::arg("shift_x") = 0.0,
           py::arg("frozen") = std::vector<int>{})
      .def_property_readonly("actuators", &M::actuators)
      .def_property_readonly("shift_y", &M::shift_y)
      .def_property_readonly("shift_x", &M::shift_x)
      .def_property_readonly("frozen", [](const M& dm) {
        std::vector<int> out;
        for (std::size_t a = 0; a < dm.frozen().size(); ++a)
          if (dm.frozen()[a]) out.push_back(dm.active()[a]);
        return out;
      })
      .def_property_readonly("pitch", &M::pitch)
      .def_property_readonly("active", &M::active)
      .def_property_readonly("positions_y", &M::positions_y)
      .def_property_readonly("positions_x", &M::positions_x)
      .def_property_readonly("pupil_influence_norm2", &M::pupil_influence_norm2)
      .def("laplacian_triplets",
           [](const M& dm) {
             const auto L = dm.laplacian();
             std::vector<int> rows, cols;
             std::vector<double> vals;
             for (Eigen::Index c = 0; c < L.outerSize(); ++c)
               for (Eigen::SparseMatrix<double>::InnerIterator it(L, c); it; ++it) {
                 rows.push_back(static_cast<int>(it.row()));
                 cols.push_back(static_cast<int>(it.col()));
                 vals.push_back(it.value());
               }
             return py::make_tuple(rows, cols, vals);
           },
           "The actuator Laplacian L as (rows, cols, values) (see FriedDM::laplacian).")
      .def("phase",
           [](const M& dm, const py::object& c, const py::object& out) {
             const T* cp = checked<T>(c, vec(dm.actuators()), "commands");
             T* o = checked<T>(out, square(dm.grid()), "out", Access::Write);
             separate(out, "out", {{c, "commands"}});
             py::gil_scoped_release release;
             dm.phase(cp, o);
           },
           py::arg("commands"), py::arg("out"))
      .def("fit",
           [](M& dm, const py::object& phase, const py::object& out) {
             const T* p = checked<T>(phase, square(dm.grid()), "phase");
             T* o = checked<T>(out, vec(dm.actuators()), "out", Access::Write);
             separate(out, "out", {{phase, "phase"}});
             py::gil_scoped_release release;
             dm.fit(p, o);
           },
           py::arg("phase"), py::arg("out"))
      .def("time_calls",
           [](M& dm, int calls, bool fit) {
             std::vector<T> phase(static_cast<std::size_t>(dm.grid()) * dm.grid(), T(0.1)), c(dm.actuators(), T(0));
             return time_calls(calls, [&] {
               if (fit)
                 dm.fit(phase.data(), c.data());
               else
                 dm.phase(c.data(), phase.data());
             });
           },
           py::arg("calls"), py::arg("fit"), "Per-call wall time [ns] of fit (or phase), timed in C++.");
}

template <class T>
void bind_mvm(py::module_& m, const char* name) {
  using V = fwfs::MVM<T>;
  py::class_<V>(m, name, "Matrix-vector reconstructor (see fwfs/mvm.hpp); use fwfs_rt.MVM.")
      .def(py::init([](int n, const std::string& kind, const fwfs::ImageGeometry<T>* geometry) {
             if (kind == "full-frame") return new V(n, fwfs::SignalKind::FullFrame, nullptr);
             if (kind == "slopes") return new V(n, fwfs::SignalKind::Slopes, geometry);
             throw std::invalid_argument("signal: expected 'full-frame' or 'slopes', got '" + kind + "'");
           }),
           py::arg("n"), py::arg("signal"), py::arg("geometry") = nullptr)
      .def_property_readonly("signal_length", &V::signal_length)
      .def("signal",
           [](V& v, const py::object& frame, const py::object& out) {
             const T* f = checked<T>(frame, square(v.n()), "frame");
             T* o = checked<T>(out, vec(v.signal_length()), "out", Access::Write);
             separate(out, "out", {{frame, "frame"}});
             py::gil_scoped_release release;
             return v.signal(f, o);
           },
           py::arg("frame"), py::arg("out"))
      .def("set_reconstructor",
           [](V& v, const py::object& R, const py::object& reference) {
             // R's row count (the actuators) is R's own; its width and the reference are the signal's
             const py::ssize_t rows =
                 py::isinstance<py::array>(R) && py::reinterpret_borrow<py::array>(R).ndim() == 2
                     ? std::max<py::ssize_t>(1, py::reinterpret_borrow<py::array>(R).shape(0))
                     : 1;
             const T* r = checked<T>(R, {rows, v.signal_length()}, "R");
             v.set_reconstructor(r, rows, checked<T>(reference, vec(v.signal_length()), "reference"));
           },
           py::arg("R"), py::arg("reference"))
      .def("reconstruct",
           [](V& v, const py::object& frame, const py::object& out) {
             const T* f = checked<T>(frame, square(v.n()), "frame");
             T* o = checked<T>(out, vec(v.actuators()), "out", Access::Write);
             separate(out, "out", {{frame, "frame"}});
             fwfs::MvmStatus st;
             {
               py::gil_scoped_release release;
               st = v.reconstruct(f, o);
             }
             return std::string(fwfs::to_string(st));
           },
           py::arg("frame"), py::arg("out"))
      .def("time_calls",
           [](V& v, const py::object& frame, int calls) {
             const T* f = checked<T>(frame, square(v.n()), "frame");
             std::vector<T> out(static_cast<std::size_t>(v.actuators()));
             return time_calls(calls, [&] { v.reconstruct(f, out.data()); });
           },
           py::arg("frame"), py::arg("calls"));
}

template <class T>
void bind_pcured(py::module_& m, const char* name) {
  using P = fwfs::PCuReD<T>;
  py::class_<P>(m, name, "PCuReD (see fwfs/pcured.hpp); use fwfs_rt.PCuReD.")
      .def(py::init<int, const std::vector<int>&, const std::vector<int>&, std::vector<double>, std::vector<double>,
                    int>(),
           py::arg("n"), py::arg("valid"), py::arg("active"), py::arg("taps_x"), py::arg("taps_y"),
           py::arg("domains") = 1)
      .def_property_readonly("actuators", &P::actuators)
      .def_property_readonly("row_width", &P::row_width)
      .def_property_readonly("row_operator_size", &P::row_operator_size)
      .def("set_row_operators",
           [](P& p, const py::object& wx, const py::object& wy) {
             // the width w is wx's own (its 4th axis, 2w + 1 chords); every other size is p's
             const auto a = py::isinstance<py::array>(wx) ? py::reinterpret_borrow<py::array>(wx) : py::array();
             const py::ssize_t band = a && a.ndim() == 5 && a.shape(3) % 2 == 1 ? a.shape(3) : 1;
             const py::ssize_t n = p.n();
             const Shape shape{n, n, 2, band, n};
             const double* x = checked<double>(wx, shape, "wx");
             const double* y = checked<double>(wy, shape, "wy");
             p.set_row_operators(static_cast<int>(band / 2), x, y);
           },
           py::arg("wx"), py::arg("wy"))
      .def("reconstruct",
           [](P& p, const py::object& sx, const py::object& sy, const py::object& out) {
             const T* x = checked<T>(sx, square(p.n()), "sx");
             const T* y = checked<T>(sy, square(p.n()), "sy");
             T* o = checked<T>(out, vec(p.actuators()), "out", Access::Write);
             separate(out, "out", {{sx, "sx"}, {sy, "sy"}});
             fwfs::PCuReDStatus st;
             {
               py::gil_scoped_release release;
               st = p.reconstruct(x, y, o);
             }
             return std::string(fwfs::to_string(st));
           },
           py::arg("sx"), py::arg("sy"), py::arg("out"))
      .def("time_calls",
           [](P& p, const py::object& sx, const py::object& sy, int calls) {
             const T* x = checked<T>(sx, square(p.n()), "sx");
             const T* y = checked<T>(sy, square(p.n()), "sy");
             std::vector<T> out(static_cast<std::size_t>(p.actuators()));
             return time_calls(calls, [&] { p.reconstruct(x, y, out.data()); });
           },
           py::arg("sx"), py::arg("sy"), py::arg("calls"));
}

template <class T>
void bind_fft(py::module_& m, const char* name) {
  using F = fwfs::Fft2<T>;
  using C = std::complex<T>;
  // The FFTW transforms alone, on an aligned buffer owned by the object: what the
  // operators' FFTs cost, for benchmarks (bench/).
  struct Holder {
    F fft;
    fwfs::AlignedBuffer<C> buf;
  };
  py::class_<Holder>(m, name, "In-place N x N FFTW transform pair on an owned aligned buffer (benchmarks).")
      .def(py::init([](int n, int threads, const std::string& planner) {
             if (n < 1 || n > 1 << 14) throw std::invalid_argument("n: must be in [1, 16384]");
             fwfs::FftOptions opt;
             opt.threads = threads;
             opt.planner = planner_from(planner);
             py::gil_scoped_release release;
             return new Holder{F(n, n, opt), fwfs::AlignedBuffer<C>(static_cast<std::size_t>(n) * n)};
           }),
           py::arg("n"), py::arg("threads") = 1, py::arg("planner") = "measure")
      .def("forward", [](Holder& h, int repeat) {
             py::gil_scoped_release release;
             for (int i = 0; i < repeat; ++i) h.fft.forward(h.buf.data());
           }, py::arg("repeat") = 1, "Run the forward transform `repeat` times in place.")
      .def("backward", [](Holder& h, int repeat) {
             py::gil_scoped_release release;
             for (int i = 0; i < repeat; ++i) h.fft.backward(h.buf.data());
           }, py::arg("repeat") = 1, "Run the backward transform `repeat` times in place.")
      .def("time_calls", [](Holder& h, int calls, int forward, int backward) {
             return time_calls(calls, [&] {
               for (int i = 0; i < forward; ++i) h.fft.forward(h.buf.data());
               for (int i = 0; i < backward; ++i) h.fft.backward(h.buf.data());
             });
           }, py::arg("calls"), py::arg("forward"), py::arg("backward"),
           "Per-call wall time [ns] of `forward` + `backward` transforms, timed in C++.");
}

// FFTW's own best plan (no flag restriction), the floor of the latency benchmarks.
template <class T>
void bind_fftw_reference(py::module_& m, const char* name) {
  using F = fwfs::FftwReference<T>;
  py::class_<F>(m, name, "FFTW's unrestricted in-place N x N plan pair (the benchmarks' floor; may allocate).")
      .def(py::init([](int n, const std::string& planner, bool fresh) {
             if (n < 1 || n > 1 << 14) throw std::invalid_argument("n: must be in [1, 16384]");
             const auto plan = planner_from(planner);
             py::gil_scoped_release release;
             if (fresh) {  // an independent planning: FFTW forgets what earlier plannings measured
               std::lock_guard<std::mutex> lock(fwfs::detail::planner_mutex());
               if constexpr (std::is_same_v<T, float>)
                 fftwf_forget_wisdom();
               else
                 fftw_forget_wisdom();
             }
             return new F(n, plan);
           }),
           py::arg("n"), py::arg("planner") = "measure", py::arg("fresh") = false,
           "fresh: forget FFTW's accumulated wisdom first, so that this planning measures anew "
           "(independent of earlier plannings in the process; plans already made are unchanged)")
      .def_property_readonly("description", &F::description)
      .def_property_readonly("allocates", &F::allocates)
      .def("time_calls", [](F& f, int calls, int forward, int backward) {
             return time_calls(calls, [&] {
               for (int i = 0; i < forward; ++i) f.forward();
               for (int i = 0; i < backward; ++i) f.backward();
             });
           }, py::arg("calls"), py::arg("forward"), py::arg("backward"),
           "Per-call wall time [ns] of `forward` + `backward` transforms, timed in C++.");
}

// ---- the real-time pipeline ------------------------------------------------------------

/// A calibration entry: a numeric array of exactly `shape` (converted to E: the values
/// are copied), as a vector.
template <class E>
std::vector<E> values(const py::dict& d, const char* key, const Shape& shape) {
  const auto a = py::array_t<E, py::array::c_style | py::array::forcecast>::ensure(d[key]);
  if (!a) throw std::invalid_argument(std::string(key) + ": expected a numeric array of shape " + shape_text(shape));
  const Shape got(a.shape(), a.shape() + a.ndim());
  if (got != shape)
    throw std::invalid_argument(std::string(key) + ": expected shape " + shape_text(shape) + ", got " +
                                shape_text(got));
  return {a.data(), a.data() + a.size()};
}

/// The same of any shape with `ndim` dimensions (its sizes are checked by the pipeline).
template <class E>
std::vector<E> values(const py::dict& d, const char* key, int ndim) {
  const auto a = py::array_t<E, py::array::c_style | py::array::forcecast>::ensure(d[key]);
  if (!a || a.ndim() != ndim)
    throw std::invalid_argument(std::string(key) + ": expected a " + std::to_string(ndim) + "-D numeric array");
  return {a.data(), a.data() + a.size()};
}

/// fwfs::Calibration<T> from the core form of a calibration (fwfs_rt.pipeline builds it):
/// masks in FFT order, every array as numpy, options and fft as dicts.
template <class T>
fwfs::Calibration<T> calibration_from(const py::dict& d) {
  fwfs::Calibration<T> c;
  c.n = d["n"].cast<int>();
  if (c.n < 2) throw std::invalid_argument("n: must be >= 2");
  const Shape nn = square(c.n);
  c.pupil = values<double>(d, "pupil", nn);
  c.masks.n = c.n;
  for (const auto& m : d["masks"].cast<std::vector<py::object>>()) c.masks.masks.push_back(to_vector(m, c.n, "masks"));
  c.masks.weights = d["weights"].cast<std::vector<double>>();
  c.masks.name = d["mask_name"].cast<std::string>();
  for (auto [dy, dx] : d["images"].cast<std::vector<std::pair<double, double>>>()) c.masks.images.push_back({dy, dx});
  c.masks.slope_x = d["slope_x"].cast<std::vector<double>>();
  c.masks.slope_y = d["slope_y"].cast<std::vector<double>>();
  const py::dict fft = d["fft"].cast<py::dict>();
  c.fft.threads = fft["threads"].cast<int>();
  c.fft.planner = planner_from(fft["planner"].cast<std::string>());
  c.subapertures = d["subapertures"].cast<int>();
  c.mirror.active = d["active"].cast<std::vector<int>>();
  const auto influence = d["influence"].cast<std::string>();
  if (influence == "bilinear")
    c.mirror.influence = fwfs::Influence::Bilinear;
  else if (influence == "gaussian")
    c.mirror.influence = fwfs::Influence::Gaussian;
  else
    throw std::invalid_argument("influence: expected 'bilinear' or 'gaussian', got '" + influence + "'");
  c.mirror.coupling = d["coupling"].cast<double>();
  c.mirror.regularisation = d["mirror_regularisation"].cast<double>();
  if (d.contains("mirror_shift") && !d["mirror_shift"].is_none()) {
    const auto s = d["mirror_shift"].cast<std::pair<double, double>>();
    c.mirror.shift_y = s.first, c.mirror.shift_x = s.second;
  }
  if (d.contains("frozen") && !d["frozen"].is_none()) c.mirror.frozen = d["frozen"].cast<std::vector<int>>();
  if (!d["background"].is_none()) c.background = values<double>(d, "background", nn);
  if (!d["flat"].is_none()) c.flat = values<double>(d, "flat", nn);
  if (!d["bad_pixels"].is_none()) c.bad_pixels = values<std::uint8_t>(d, "bad_pixels", nn);
  const auto seed = d["seed"].cast<std::string>();
  if (seed == "mvm")
    c.seed = fwfs::SeedKind::MvmFullFrame;
  else if (seed == "mvm-slopes")
    c.seed = fwfs::SeedKind::MvmSlopes;
  else if (seed == "pcured")
    c.seed = fwfs::SeedKind::PCuReD;
  else
    throw std::invalid_argument("seed: expected 'mvm', 'mvm-slopes' or 'pcured', got '" + seed + "'");
  if (c.seed == fwfs::SeedKind::PCuReD) {
    c.taps_x = d["taps_x"].cast<std::vector<double>>();
    c.taps_y = d["taps_y"].cast<std::vector<double>>();
    c.reference_x = values<T>(d, "reference_x", 2);
    c.reference_y = values<T>(d, "reference_y", 2);
    c.domains = d["domains"].cast<int>();
    // the row-global operators (absent or row_width -1: the taps); packed, float64
    if (d.contains("row_width") && !d["row_width"].is_none()) c.row_width = d["row_width"].cast<int>();
    if (c.row_width >= 0) {
      c.row_x = values<double>(d, "row_x", 1);
      c.row_y = values<double>(d, "row_y", 1);
    }
  } else {
    c.R = values<T>(d, "R", 2);
    c.reference = values<T>(d, "reference", 1);
  }
  const py::dict o = d["options"].cast<py::dict>();
  c.options.iterations = o["iterations"].cast<int>();
  c.options.alpha = o["alpha"].cast<double>();
  c.options.prior = o["prior"].cast<double>();
  c.options.gain = o["gain"].cast<double>();
  c.options.leak = o["leak"].cast<double>();
  c.options.clip = o["clip"].cast<double>();
  c.options.saturation = o["saturation"].cast<double>();
  c.options.max_saturated = o["max_saturated"].cast<double>();
  c.options.telemetry = o["telemetry"].cast<int>();
  c.options.telemetry_frames = o["telemetry_frames"].cast<bool>();
  c.options.lock_factor = o["lock_factor"].cast<double>();
  c.options.lock_frames = o["lock_frames"].cast<int>();
  c.options.lock_memory = o["lock_memory"].cast<int>();
  // the fit's precision: a choice of the solve, not of the calibration (absent: the default)
  if (d.contains("fit_precision") && !d["fit_precision"].is_none()) {
    const auto p = d["fit_precision"].cast<std::string>();
    bool known = false;
    for (auto f : {fwfs::FitPrecision::Auto, fwfs::FitPrecision::Double, fwfs::FitPrecision::Float,
                   fwfs::FitPrecision::FloatRefined})
      if (p == fwfs::to_string(f)) c.options.fit_precision = f, known = true;
    if (!known)
      throw py::value_error("fit_precision: expected 'auto', 'double', 'float' or 'float-refined', got '" + p + "'");
  }
  // the threads a frame is split over: the machine's, not the calibration's (absent:
  // one thread)
  if (d.contains("pool") && !d["pool"].is_none()) {
    const py::dict pool = d["pool"].cast<py::dict>();
    c.options.threads = pool["threads"].cast<int>();
    c.options.pin = pool["pin"].cast<std::vector<int>>();
  }
  return c;
}

py::dict record_dict(const fwfs::TelemetryRecord& r) {
  py::dict out;
  out["frame"] = r.frame;
  out["status"] = std::string(fwfs::to_string(static_cast<fwfs::PipelineStatus>(r.status)));
  out["nope_iterations"] = r.nope_iterations;
  out["residual_first"] = r.residual_first;
  out["residual_last"] = r.residual_last;
  py::dict ns;
  for (int k = 0; k < fwfs::kStages; ++k) ns[fwfs::to_string(static_cast<fwfs::Stage>(k))] = r.ns[k];
  out["ns"] = ns;
  return out;
}

template <class T>
void bind_pipeline(py::module_& m, const char* name) {
  using P = fwfs::Pipeline<T>;
  py::class_<P>(m, name, "The real-time pipeline (see fwfs/pipeline.hpp); use fwfs_rt.Pipeline.")
      .def(py::init([](const py::dict& d) {
             auto cal = calibration_from<T>(d);
             py::gil_scoped_release release;
             return new P(cal);
           }),
           py::arg("calibration"))
      .def_property_readonly("frame_size", &P::frame_size)
      .def_property_readonly("actuators", &P::actuators)
      .def_property_readonly("frames", &P::frames)
      .def_property_readonly("fft_may_allocate", [](const P& p) { return p.stages().fft_may_allocate(); })
      .def_property_readonly("threads", [](const P& p) { return p.stages().options().threads; })
      .def_property_readonly("gain", &P::gain)
      .def_property_readonly("leak", &P::leak)
      .def_property_readonly("clip", &P::clip)
      .def("set_controller", &P::set_controller, py::arg("gain"), py::arg("leak"), py::arg("clip"))
      .def_property_readonly("commands",
                             [](const P& p) {
                               py::array_t<T> a(p.actuators());
                               std::copy(p.commands(), p.commands() + p.actuators(), a.mutable_data());
                               return a;
                             })
      .def("reset", &P::reset)
      .def("set_commands",
           [](P& p, const py::object& commands) {
             const T* c = checked<T>(commands, vec(p.actuators()), "commands");
             if (!p.set_commands(c)) throw std::invalid_argument("commands: expected finite values");
           },
           py::arg("commands"))
      .def("process",
           [](P& p, const py::object& frame, const py::object& out) {
             const T* f = checked<T>(frame, square(p.stages().n()), "frame");
             T* o = checked<T>(out, vec(p.actuators()), "out", Access::Write);
             separate(out, "out", {{frame, "frame"}});
             fwfs::PipelineStatus s;
             {
               py::gil_scoped_release release;
               s = p.process(f, o);
             }
             return std::string(fwfs::to_string(s));
           },
           py::arg("frame"), py::arg("out"))
      .def("last_record", [](const P& p) { return record_dict(p.last_record()); })
      .def("time_calls",
           [](P& p, const py::object& frame, int calls) {
             const T* f = checked<T>(frame, square(p.stages().n()), "frame");
             std::vector<T> out(static_cast<std::size_t>(p.actuators()));
             return time_calls(calls, [&] { p.process(f, out.data()); });
           },
           py::arg("frame"), py::arg("calls"),
           "Per-call wall time [ns] of process(frame), timed in C++ (the integrator runs: reset after).")
      .def("time_frames",
           [](P& p, const py::handle& frames) {
             // the latency harness (fwfs_rt.latency): each frame processed in turn, timed in C++
             const auto n = static_cast<py::ssize_t>(p.stages().n());
             py::ssize_t count = 1;  // the frame count is the argument's own (>= 1); the rest is checked
             if (py::isinstance<py::array>(frames)) {
               const auto a = py::reinterpret_borrow<py::array>(frames);
               if (a.ndim() == 3 && a.shape(0) >= 1) count = a.shape(0);
             }
             const T* f = checked<T>(frames, {count, n, n}, "frames");
             std::vector<T> out(static_cast<std::size_t>(p.actuators()));
             std::vector<std::int64_t> ns(static_cast<std::size_t>(count) * (fwfs::kStages + 1));
             {
               py::gil_scoped_release release;
               for (py::ssize_t k = 0; k < count; ++k) {
                 const auto t0 = std::chrono::steady_clock::now();
                 p.process(f + static_cast<std::size_t>(k) * n * n, out.data());
                 const auto t1 = std::chrono::steady_clock::now();
                 const auto& r = p.last_record();
                 std::int64_t* row = ns.data() + static_cast<std::size_t>(k) * (fwfs::kStages + 1);
                 row[0] = std::chrono::duration_cast<std::chrono::nanoseconds>(t1 - t0).count();
                 for (int s = 0; s < fwfs::kStages; ++s) row[s + 1] = r.ns[s];
               }
             }
             py::array_t<std::int64_t> a({static_cast<py::ssize_t>(count), static_cast<py::ssize_t>(fwfs::kStages + 1)});
             std::copy(ns.begin(), ns.end(), a.mutable_data());
             return a;
           },
           py::arg("frames"),
           "Processes frames[k] (count x N x N) in turn; per frame [ns]: the call's wall time, then the "
           "record's stages (preprocess, seed, nope, fit, control, total). The integrator runs.")
      .def("offer",
           [](P& p, const py::dict& d) {
             auto cal = calibration_from<T>(d);
             std::unique_ptr<fwfs::PipelineStages<T>> next;
             {
               py::gil_scoped_release release;
               next = std::make_unique<fwfs::PipelineStages<T>>(cal);
             }
             return p.offer(std::move(next));
           },
           py::arg("calibration"),
           "Builds the stages of a new calibration here and hands them to the loop, which takes them at its "
           "next frame; False when the frame size or actuator count differs.")
      .def("collect", &P::collect)
      .def_property_readonly("pending", &P::pending)
      .def_property_readonly("telemetry_dropped", [](P& p) { return p.telemetry().dropped(); })
      .def_property_readonly("telemetry_available", [](P& p) { return p.telemetry().available(); })
      .def("drain_telemetry",
           [](P& p, int most) {
             auto& ring = p.telemetry();
             const std::size_t na = ring.actuators(), nf = ring.frame_values();
             const std::size_t k = std::min<std::size_t>(ring.available(), most < 0 ? ring.capacity() : std::size_t(most));
             py::array_t<std::uint64_t> frame(static_cast<py::ssize_t>(k));
             py::array_t<std::int32_t> status(static_cast<py::ssize_t>(k)), iters(static_cast<py::ssize_t>(k));
             py::array_t<double> r0(static_cast<py::ssize_t>(k)), r1(static_cast<py::ssize_t>(k));
             py::array_t<std::int64_t> ns({static_cast<py::ssize_t>(k), static_cast<py::ssize_t>(fwfs::kStages)});
             py::array_t<T> cmd({static_cast<py::ssize_t>(k), static_cast<py::ssize_t>(na)});
             py::array_t<T> frames({static_cast<py::ssize_t>(nf ? k : 0), static_cast<py::ssize_t>(nf)});
             std::size_t got = 0;
             {
               py::gil_scoped_release release;
               fwfs::TelemetryRecord r;
               while (got < k && ring.pop(r, cmd.mutable_data() + got * na, nf ? frames.mutable_data() + got * nf : nullptr)) {
                 frame.mutable_data()[got] = r.frame;
                 status.mutable_data()[got] = r.status;
                 iters.mutable_data()[got] = r.nope_iterations;
                 r0.mutable_data()[got] = r.residual_first;
                 r1.mutable_data()[got] = r.residual_last;
                 for (int s = 0; s < fwfs::kStages; ++s) ns.mutable_data()[got * fwfs::kStages + s] = r.ns[s];
                 ++got;
               }
             }
             py::dict out;
             out["frame"] = frame;
             out["status"] = status;
             out["nope_iterations"] = iters;
             out["residual_first"] = r0;
             out["residual_last"] = r1;
             out["ns"] = ns;
             out["commands"] = cmd;
             out["frames"] = frames;
             return out;
           },
           py::arg("most") = -1,
           "Pops up to `most` records (all waiting when < 0) into arrays: frame counter, status code, NOPE "
           "iterations, first and last residual norms, per-stage ns (frames x 6, Stage order), commands and, "
           "when recorded, frames.");
}

}  // namespace

PYBIND11_MODULE(_core, m) {
  m.doc() = "fwfs_rt C++ core: mask catalogue, Fourier-type sensor operators, image geometry.";
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const std::invalid_argument& e) {
      PyErr_SetString(PyExc_ValueError, e.what());
    }
  });

  m.def("disc_pupil",
        [](int n, double d, double obstruction) {
          auto v = fwfs::disc_pupil(n, d, obstruction);
          Arr<double> a({n, n});
          std::copy(v.begin(), v.end(), a.mutable_data());
          return a;
        },
        py::arg("n"), py::arg("d"), py::arg("obstruction") = 0.0);

  py::class_<fwfs::MaskSpec>(m, "MaskSpec", "A catalogue mask set as analytic functions (see fwfs/masks.hpp).")
      .def_readonly("name", &fwfs::MaskSpec::name)
      .def_property_readonly("weights",
                             [](const fwfs::MaskSpec& s) {
                               std::vector<double> w;
                               for (const auto& c : s.channels) w.push_back(c.weight);
                               return w;
                             })
      .def_property_readonly("images",
                             [](const fwfs::MaskSpec& s) {
                               std::vector<std::pair<double, double>> v;
                               for (auto o : s.images) v.emplace_back(o.dy, o.dx);
                               return v;
                             })
      .def_readonly("slope_x", &fwfs::MaskSpec::slope_x)
      .def_readonly("slope_y", &fwfs::MaskSpec::slope_y);

  m.def("sample", &sample_py, py::arg("spec"), py::arg("n"), py::arg("modulation_radius") = 0.0,
        py::arg("modulation_points") = 0,
        "Sample a mask set on the n x n grid (FFT order); returns (list of complex arrays, weights).");

  namespace mk = fwfs::masks;
  m.def("pyramid", &mk::pyramid, py::arg("n"), py::arg("offset"));
  m.def("flattened_pyramid", &mk::flattened_pyramid, py::arg("n"), py::arg("offset"));
  m.def("n_sided_pyramid", &mk::n_sided_pyramid, py::arg("n"), py::arg("sides"), py::arg("radius"),
        py::arg("theta0"));
  m.def("three_sided_pyramid", &mk::three_sided_pyramid, py::arg("n"), py::arg("radius"), py::arg("theta0"));
  m.def("x_roof", &mk::x_roof, py::arg("n"), py::arg("offset"));
  m.def("y_roof", &mk::y_roof, py::arg("n"), py::arg("offset"));
  m.def("two_roofs", &mk::two_roofs, py::arg("n"), py::arg("offset"));
  m.def("cone", &mk::cone, py::arg("n"), py::arg("radius"));
  m.def("zernike", &mk::zernike, py::arg("n"), py::arg("d"), py::arg("delta"), py::arg("diameter"));
  m.def("iquad", &mk::iquad, py::arg("n"));
  m.def("bio_edge", &mk::bio_edge, py::arg("n"), py::arg("d"), py::arg("offset"), py::arg("width"));
  m.def("deep_pyramid",
        [](int n, double a, const py::object& d) {
          if (n < 2) throw std::invalid_argument("n: must be >= 2");
          return mk::deep_pyramid(n, a, to_vector(d, n, "d"));
        },
        py::arg("n"), py::arg("offset"), py::arg("d"));
  m.def("custom",
        [](int n, const std::vector<py::object>& arrays, const std::vector<double>& weights) {
          if (n < 2) throw std::invalid_argument("n: must be >= 2");
          std::vector<std::vector<std::complex<double>>> v;
          for (const auto& a : arrays) v.push_back(to_vector(a, n, "masks"));
          return mk::custom(n, std::move(v), weights);
        },
        py::arg("n"), py::arg("masks"), py::arg("weights"));

  bind_sensor<float>(m, "SensorF32");
  bind_sensor<double>(m, "SensorF64");
  bind_geometry<float>(m, "GeometryF32");
  bind_geometry<double>(m, "GeometryF64");
  bind_nope<float>(m, "NopeF32");
  bind_nope<double>(m, "NopeF64");
  const char* command_doc =
      "NOPE on the command-space oversampled model (see fwfs/command_model.hpp); use "
      "fwfs_rt.reconstructors.OversampledNope.";
  const char* fine_doc =
      "NOPE on the command-space oversampled model in its real-time form (see fwfs/fine_model.hpp); use "
      "fwfs_rt.reconstructors.OversampledNope.";
  bind_command_nope<float>(m, "CommandNopeF32", command_doc);
  bind_command_nope<double>(m, "CommandNopeF64", command_doc);
  bind_command_nope<float, fwfs::FineModel>(m, "FineNopeF32", fine_doc);
  bind_command_nope<double, fwfs::FineModel>(m, "FineNopeF64", fine_doc);
  bind_subpixel_nope<float>(m, "SubpixelNopeF32");
  bind_subpixel_nope<double>(m, "SubpixelNopeF64");
  bind_mirror<float>(m, "FriedDMF32");
  bind_mirror<double>(m, "FriedDMF64");
  bind_mvm<float>(m, "MVMF32");
  bind_mvm<double>(m, "MVMF64");
  bind_pcured<float>(m, "PCuReDF32");
  bind_pcured<double>(m, "PCuReDF64");
  m.attr("DEFAULT_COUPLING") = fwfs::MirrorOptions{}.coupling;
  m.attr("MAX_MIRROR_SHIFT") = fwfs::max_mirror_shift;
  bind_pipeline<float>(m, "PipelineF32");
  bind_pipeline<double>(m, "PipelineF64");
  m.attr("PIPELINE_STAGES") = [] {
    std::vector<std::string> v;
    for (int k = 0; k < fwfs::kStages; ++k) v.emplace_back(fwfs::to_string(static_cast<fwfs::Stage>(k)));
    return v;
  }();
  m.attr("PIPELINE_STATUSES") = [] {
    std::vector<std::string> v;
    for (int k = 0; k <= static_cast<int>(fwfs::PipelineStatus::LockReset); ++k)
      v.emplace_back(fwfs::to_string(static_cast<fwfs::PipelineStatus>(k)));
    return v;
  }();
  m.attr("MAX_POOL_THREADS") = fwfs::kMaxPoolThreads;
  m.attr("PIPELINE_DEFAULTS") = [] {
    const fwfs::PipelineOptions o;
    py::dict d;
    d["iterations"] = o.iterations;
    d["alpha"] = o.alpha;
    d["prior"] = o.prior;
    d["gain"] = o.gain;
    d["leak"] = o.leak;
    d["clip"] = o.clip;
    d["saturation"] = o.saturation;
    d["max_saturated"] = o.max_saturated;
    d["telemetry"] = o.telemetry;
    d["telemetry_frames"] = o.telemetry_frames;
    d["lock_factor"] = o.lock_factor;
    d["lock_frames"] = o.lock_frames;
    d["lock_memory"] = o.lock_memory;
    d["threads"] = o.threads;
    d["fit_precision"] = std::string(fwfs::to_string(o.fit_precision));
    return d;
  }();
  bind_fft<float>(m, "FftF32");
  bind_fft<double>(m, "FftF64");
  bind_fftw_reference<float>(m, "FftwBestF32");
  bind_fftw_reference<double>(m, "FftwBestF64");
}
