// fwfs/calibration_file.hpp -- calibration files in FITS: load_calibration and
// save_calibration of a fwfs::Calibration<T> (pipeline.hpp), with cfitsio.
//
// The one header of the core that needs cfitsio: include <fitsio.h> on the include
// path and link cfitsio (the CMake target fwfs_rt::fits does both). fwfs/fwfs.hpp does
// not include it, so fwfs_rt::core needs no cfitsio.
//
// The layout is docs/calibration_file.md: a primary HDU without data whose header holds
// the format's identity (FWFSFMT, FWFSVER), the sizes, the seed, the mask set's name and
// every option, then one image extension per array (EXTNAME PUPIL, MASK_RE, MASK_IM,
// WEIGHTS, ...), CHECKSUM and DATASUM on every HDU. Python's fwfs_rt.calibration_file
// reads and writes the same files: masks are stored in centred order (pixel (i, j) of a
// channel holds frequency (i - N/2, j - N/2) [focal pixels]) and converted here to and
// from the FFT order of fwfs::MaskSet.
//
// load_calibration verifies every HDU's checksums, the identity and version, and every
// array's type and shape against the primary header's sizes, and throws
// std::runtime_error naming the file, the HDU or keyword and what was expected; it
// returns a calibration only when all of the file is good. save_calibration checks the
// calibration (std::invalid_argument naming the field), writes a temporary file beside
// the target and renames it into place, so that a failed write leaves no partial file.
// Neither is for the loop thread: they allocate and do file I/O. Files are closed on
// every path. cfitsio keeps one error-message stack per process: calls from several
// threads at once need a cfitsio built reentrant (Debian's is).
#pragma once

#include <fitsio.h>

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <initializer_list>
#include <limits>
#include <map>
#include <random>
#include <stdexcept>
#include <string>
#include <system_error>
#include <type_traits>
#include <vector>
#if __has_include(<charconv>)
#include <charconv>
#endif

#include "pipeline.hpp"

namespace fwfs {

/// Value of the primary header's FWFSFMT keyword.
inline constexpr const char* calibration_format = "fwfs_rt calibration";
/// Value of FWFSVER: the layout version written. The loader reads it and every older one
/// (docs/calibration_file.md, "Versioning"): version 2 had no ROWWIDTH, NROWX, NROWY,
/// ROW_X or ROW_Y (a PCuReD seed preprocessed by its taps), version 1 also no MIRSHFTY,
/// MIRSHFTX, NFROZEN or FROZEN (an unshifted mirror, no frozen actuator).
inline constexpr int calibration_version = 3;
/// The oldest FWFSVER the loader reads.
inline constexpr int calibration_oldest_version = 1;

namespace calibration_detail {

inline constexpr long long fits_block = 2880;  // FITS record [bytes]
inline constexpr int max_grid = 65536, max_subapertures = 46339;
// Bounds on what a file may ask the loader to allocate or run, so that a damaged count
// is refused rather than obeyed: NOPE iterations per frame (a real-time frame runs a
// handful; 10^4 already take tens of ms at the smallest grids, far beyond any loop's
// frame), FFTW threads per transform, and the telemetry ring's memory (1 GiB: at the
// ELT's 160^2 frames and 4453 actuators still 8900 records with frames, 58000 without).
inline constexpr long long max_iterations = 10000, max_fft_threads = 1024;  // ITERS: as Python's MAX_PIPELINE_ITERATIONS
inline constexpr long long max_telemetry_bytes = 1LL << 30;

// Comments of the primary header's keywords (identical to the Python writer's).
struct KeyDoc {
  const char* key;
  const char* comment;
};
inline constexpr KeyDoc primary_keys[] = {
    {"FWFSFMT", "file format"},
    {"FWFSVER", "format version"},
    {"DTYPE", "precision of R and the references"},
    {"SEED", "seed: mvm, mvm-slopes or pcured"},
    {"N", "detector grid [pixels]"},
    {"NCHAN", "mask channels"},
    {"NIMAGES", "separated pupil images (0 = none)"},
    {"NSUB", "mirror subapertures across"},
    {"NACT", "active actuators (command length)"},
    {"SIGLEN", "MVM signal length [values]"},
    {"BOXROWS", "pupil box of the slope maps: rows"},
    {"BOXCOLS", "pupil box of the slope maps: columns"},
    {"NTAPSX", "PCuReD row kernel length (odd)"},
    {"NTAPSY", "PCuReD column kernel length (odd)"},
    {"DOMAINS", "PCuReD domains per axis"},
    {"ROWWIDTH", "PCuReD row-global width; -1 = taps"},
    {"NROWX", "PCuReD row-global x operator [coefficients]"},
    {"NROWY", "PCuReD row-global y operator [coefficients]"},
    {"MASKNAME", "mask set name"},
    {"HASSLX", "HDU SLOPE_X present"},
    {"HASSLY", "HDU SLOPE_Y present"},
    {"HASBKG", "HDU BACKGRND present"},
    {"HASFLAT", "HDU FLAT present"},
    {"HASBADPX", "HDU BADPIX present"},
    {"INFLUENC", "mirror influence: bilinear or gaussian"},
    {"COUPLING", "gaussian influence at the next actuator"},
    {"MIRREG", "mirror fit Tikhonov weight (rel.)"},
    {"MIRSHFTY", "mirror registration shift y [pixels]"},
    {"MIRSHFTX", "mirror registration shift x [pixels]"},
    {"NFROZEN", "frozen (stuck) actuators (0 = none)"},
    {"FFTTHRDS", "FFTW threads per transform"},
    {"FFTPLAN", "FFTW planner effort"},
    {"ITERS", "NOPE iterations per frame (0: seed alone)"},
    {"ALPHA", "NOPE Nesterov parameter"},
    {"PRIOR", "weight of the fit's Laplacian prior"},
    {"GAIN", "integrator gain"},
    {"LEAK", "integrator leak"},
    {"CLIP", "command stroke [rad]; 0 = no clipping"},
    {"SATURATE", "saturation level [frame units]; 0 = none"},
    {"MAXSAT", "fraction of good pixels allowed saturated"},
    {"TELEMTRY", "telemetry records held [frames]"},
    {"TELFRAME", "telemetry also records raw frames"},
    {"LOCKFAC", "loss of lock: rms above this x level; 0 = off"},
    {"LOCKFRM", "loss of lock: for so many frames [frames]"},
    {"LOCKMEM", "loss of lock: level averaging [frames]"},
};

inline const char* key_comment(const std::string& key) {
  for (const auto& k : primary_keys)
    if (key == k.key) return k.comment;
  return "";
}

// The image extensions: name, EXTNAME comment, BUNIT ("" = none).
struct HduDoc {
  const char* name;
  const char* comment;
  const char* bunit;
};
inline constexpr HduDoc hdus[] = {
    {"PUPIL", "pupil amplitude (N, N)", ""},
    {"MASK_RE", "mask real parts (NCHAN, N, N), centred", ""},
    {"MASK_IM", "mask imaginary parts (NCHAN, N, N), centred", ""},
    {"WEIGHTS", "channel weights (NCHAN)", ""},
    {"IMAGES", "pupil-image offsets (dy, dx) [pixels]", "pixel"},
    {"SLOPE_X", "slope-map x coefficients (NIMAGES)", ""},
    {"SLOPE_Y", "slope-map y coefficients (NIMAGES)", ""},
    {"ACTIVE", "active actuators i*(NSUB+1)+j (NACT)", ""},
    {"FROZEN", "frozen actuators i*(NSUB+1)+j (NFROZEN)", ""},
    {"BACKGRND", "background subtracted [frame units]", ""},
    {"FLAT", "flat-field gains frames are divided by", ""},
    {"BADPIX", "bad-pixel map (N, N), 1 = bad", ""},
    {"R", "MVM commands [rad] per unit signal", "rad"},
    {"REF", "MVM reference signal (SIGLEN)", ""},
    {"TAPS_X", "PCuReD row kernel (NTAPSX)", ""},
    {"TAPS_Y", "PCuReD column kernel (NTAPSY)", ""},
    {"REF_X", "PCuReD reference x slopes (BOXROWS, BOXCOLS)", ""},
    {"REF_Y", "PCuReD reference y slopes (BOXROWS, BOXCOLS)", ""},
    {"ROW_X", "PCuReD row-global x-chord operators, packed", ""},
    {"ROW_Y", "PCuReD row-global y-chord operators, packed", ""},
};

inline const HduDoc* hdu_doc(const std::string& name) {
  for (const auto& h : hdus)
    if (name == h.name) return &h;
  return nullptr;
}

// Optional HDUs and the primary keyword that says each is present.
struct Optional {
  const char* hdu;
  const char* key;
};
inline constexpr Optional optional_hdus[] = {
    {"SLOPE_X", "HASSLX"}, {"SLOPE_Y", "HASSLY"}, {"BACKGRND", "HASBKG"}, {"FLAT", "HASFLAT"}, {"BADPIX", "HASBADPX"}};

inline const char* planner_name(Planner p) {
  switch (p) {
    case Planner::Estimate: return "estimate";
    case Planner::Measure: return "measure";
    case Planner::Patient: return "patient";
    case Planner::Exhaustive: return "exhaustive";
  }
  return "measure";
}

// cfitsio's text for a status plus its error-message stack (emptied here).
inline std::string cfitsio_message(int status) {
  char text[FLEN_STATUS] = {0};
  fits_get_errstatus(status, text);
  std::string out = std::string("cfitsio status ") + std::to_string(status) + ": " + text;
  char msg[FLEN_ERRMSG];
  std::string stack;
  while (fits_read_errmsg(msg)) {
    if (!stack.empty()) stack += "; ";
    stack += msg;
  }
  return stack.empty() ? out : out + " (" + stack + ")";
}

// A shape in numpy order, as Python prints a tuple: (3,), (2, 4), ().
inline std::string shape_text(const std::vector<long long>& s) {
  std::string out = "(";
  for (std::size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + (s.size() == 1 ? ",)" : ")");
}

// The shortest %G text of v that reads back as the same double, with a decimal point in
// its mantissa: the Python writer's rule, so that both write equal cards.
inline std::string real_text(double v) {
  std::string s;
  for (int p = 1; p <= 17; ++p) {
#if defined(__cpp_lib_to_chars)
    char buf[64];
    const auto r = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::general, p);
    s.assign(buf, r.ptr);
    for (auto& ch : s) ch = ch == 'e' ? 'E' : ch;
    double back = 0;
    std::from_chars(s.data(), s.data() + s.size(), back);
#else
    char buf[64];
    std::snprintf(buf, sizeof buf, "%.*G", p, v);  // needs the "C" numeric locale
    s = buf;
    const double back = std::strtod(buf, nullptr);
#endif
    if (back == v) break;
  }
  const auto e = s.find('E');
  std::string mantissa = s.substr(0, e), exponent = e == std::string::npos ? "" : s.substr(e);
  if (mantissa.find('.') == std::string::npos) mantissa += ".0";
  return mantissa + exponent;
}

// An 80-character card of a real value, written exactly.
inline std::string real_card(const std::string& key, double v, const std::string& comment) {
  std::string k = key;
  k.resize(8, ' ');
  std::string value = real_text(v);
  if (value.size() < 20) value.insert(0, 20 - value.size(), ' ');
  std::string card = k + "= " + value + " / " + comment;
  if (card.size() > 80) card.resize(80);
  return card;
}

template <class E>
struct fits_type;
template <>
struct fits_type<double> {
  static constexpr int datatype = TDOUBLE, bitpix = DOUBLE_IMG;
};
template <>
struct fits_type<float> {
  static constexpr int datatype = TFLOAT, bitpix = FLOAT_IMG;
};
template <>
struct fits_type<int> {
  static constexpr int datatype = TINT, bitpix = LONG_IMG;
};
template <>
struct fits_type<std::uint8_t> {
  static constexpr int datatype = TBYTE, bitpix = BYTE_IMG;
};

template <class T>
constexpr const char* dtype_name() {
  return std::is_same_v<T, float> ? "float32" : "float64";
}

// An open cfitsio file, closed when the handle goes (also when a constructor throws).
struct Handle {
  fitsfile* f = nullptr;
  Handle() = default;
  Handle(const Handle&) = delete;
  Handle& operator=(const Handle&) = delete;
  ~Handle() { close(); }
  /// Closes the file; cfitsio's status (0 = fine, also when none was open).
  int close() noexcept {
    int st = 0;
    if (f) fits_close_file(f, &st);
    f = nullptr;
    return st;
  }
};

// ---- reading ---------------------------------------------------------------------------

class Reader {
 public:
  explicit Reader(const std::string& path) : path_(path) {
    std::error_code ec;
    if (!std::filesystem::is_regular_file(path, ec)) fail("no such file");
    const auto size = std::filesystem::file_size(path, ec);
    if (ec) fail("cannot read its size: " + ec.message());
    size_ = static_cast<long long>(size);
    if (size_ == 0 || size_ % fits_block)
      fail("truncated or not FITS: its size (" + std::to_string(size_) +
           " bytes) is not a whole number of 2880-byte FITS records");
    fits_clear_errmsg();
    int st = 0;
    if (fits_open_diskfile(&file_.f, path.c_str(), READONLY, &st)) {
      file_.f = nullptr;
      fail("not a readable FITS file (truncated?): " + cfitsio_message(st));
    }
    // the identity first, so that another FITS file is named as such
    select("");
    const std::string fmt = text("FWFSFMT");
    if (fmt != calibration_format)
      fail(std::string("primary header: keyword FWFSFMT: expected '") + calibration_format + "', got '" + fmt +
           "': not a calibration file");
    verify_all();
  }
  Reader(const Reader&) = delete;
  Reader& operator=(const Reader&) = delete;

  [[noreturn]] void fail(const std::string& what) const {
    throw std::runtime_error("load_calibration: calibration file '" + path_ + "': " + what);
  }

  bool has(const std::string& hdu) const { return index_.count(hdu) != 0; }
  const std::vector<std::string>& names() const { return order_; }

  // ---- keywords of the primary header ("" hdu) or of an extension ----
  void select(const std::string& hdu) {
    int type = 0, st = 0;
    const int k = hdu.empty() ? 1 : index_.at(hdu);
    if (fits_movabs_hdu(file_.f, k, &type, &st)) fail(where(hdu) + ": cannot read: " + cfitsio_message(st));
    current_ = hdu;
  }

  // the raw value text of a keyword of the current HDU, and its FITS type (C, L, I, F,
  // X; U: undefined); false when absent
  bool raw(const char* key, std::string& value, char& type) {
    char v[FLEN_VALUE] = {0}, c[FLEN_COMMENT] = {0};
    int st = 0;
    if (fits_read_keyword(file_.f, key, v, c, &st)) {
      if (st == KEY_NO_EXIST) {
        fits_clear_errmsg();
        return false;
      }
      fail(where(current_) + ": keyword " + key + ": cannot read: " + cfitsio_message(st));
    }
    value = v;
    if (value.empty()) {
      type = 'U';
      return true;
    }
    if (fits_get_keytype(v, &type, &st)) {
      fits_clear_errmsg();
      type = 'U';
    }
    return true;
  }

  std::string present(const char* key, std::string& value, char& type) {
    if (!raw(key, value, type)) {
      const std::string doc = current_.empty() ? key_comment(key) : "";
      fail(where(current_) + ": keyword " + key + " is missing (" + (doc.empty() ? key : doc) + ")");
    }
    return value;
  }

  long long integer(const char* key, long long lo, long long hi = std::numeric_limits<long long>::max()) {
    std::string v;
    char t;
    present(key, v, t);
    if (t != 'I') fail(where(current_) + ": keyword " + key + ": expected an integer, got " + v);
    long long x = 0;
    int st = 0;
    if (fits_read_key(file_.f, TLONGLONG, key, &x, nullptr, &st))
      fail(where(current_) + ": keyword " + key + ": expected an integer, got " + v);
    if (x < lo || x > hi)
      fail(where(current_) + ": keyword " + key + ": expected an integer in [" + std::to_string(lo) + ", " +
           (hi == std::numeric_limits<long long>::max() ? std::string("inf") : std::to_string(hi)) + "], got " +
           std::to_string(x));
    return x;
  }

  double real(const char* key) {
    std::string v;
    char t;
    present(key, v, t);
    if (t != 'I' && t != 'F') fail(where(current_) + ": keyword " + key + ": expected a real number, got " + v);
    double x = 0;
    int st = 0;
    if (fits_read_key(file_.f, TDOUBLE, key, &x, nullptr, &st))
      fail(where(current_) + ": keyword " + key + ": expected a real number, got " + v);
    if (!std::isfinite(x))  // 1E999 and the like overflow to inf
      fail(where(current_) + ": keyword " + key + ": expected a finite number, got " + v);
    return x;
  }

  /// A real keyword that must satisfy `ok`; `expected` says what it must be.
  template <class Ok>
  double real(const char* key, Ok ok, const char* expected) {
    const double x = real(key);
    if (!ok(x)) fail(where(current_) + ": keyword " + key + ": expected " + expected + ", got " + real_text(x));
    return x;
  }

  bool logical(const char* key) {
    std::string v;
    char t;
    present(key, v, t);
    if (t != 'L') fail(where(current_) + ": keyword " + key + ": expected T or F, got " + v);
    int x = 0, st = 0;
    if (fits_read_key(file_.f, TLOGICAL, key, &x, nullptr, &st))
      fail(where(current_) + ": keyword " + key + ": expected T or F, got " + v);
    return x != 0;
  }

  std::string text(const char* key) {
    std::string v;
    char t;
    present(key, v, t);
    if (t != 'C') fail(where(current_) + ": keyword " + key + ": expected a string, got " + v);
    char x[FLEN_VALUE] = {0};
    int st = 0;
    if (fits_read_key(file_.f, TSTRING, key, x, nullptr, &st))
      fail(where(current_) + ": keyword " + key + ": cannot read: " + cfitsio_message(st));
    return x;
  }

  std::string choice(const char* key, std::initializer_list<const char*> allowed) {
    const std::string v = text(key);
    std::string list;
    for (const char* a : allowed) {
      if (v == a) return v;
      list += std::string(list.empty() ? "" : ", ") + "'" + a + "'";
    }
    fail(where(current_) + ": keyword " + key + ": expected one of " + list + ", got '" + v + "'");
  }

  // ---- arrays ----
  /// The data of HDU `hdu`, checked against `shape` (numpy order: slowest axis first)
  /// and BITPIX `bitpix`, converted by cfitsio to E.
  template <class E>
  std::vector<E> image(const std::string& hdu, const std::vector<long long>& shape, int bitpix, const char* sizes) {
    select(hdu);
    int bp = 0, naxis = 0, st = 0;
    long axes[9] = {0};
    if (fits_get_img_param(file_.f, 9, &bp, &naxis, axes, &st))
      fail("HDU " + hdu + ": cannot read its image parameters: " + cfitsio_message(st));
    if (bp != bitpix)
      fail("HDU " + hdu + ": expected BITPIX = " + std::to_string(bitpix) + ", got " + std::to_string(bp));
    std::string v;
    char t;
    if ((raw("BSCALE", v, t) && real("BSCALE") != 1.0) || (raw("BZERO", v, t) && real("BZERO") != 0.0))
      fail("HDU " + hdu + ": scaled data (BSCALE/BZERO) is not part of the format");
    std::vector<long long> got;
    for (int i = std::min(naxis, 9) - 1; i >= 0; --i) got.push_back(axes[i]);
    if (naxis > 9 || got != shape)
      fail("HDU " + hdu + ": expected shape " + shape_text(shape) + " " + sizes + ", got " +
           (naxis > 9 ? std::to_string(naxis) + " axes" : shape_text(got)));
    long long count = 1;
    for (auto s : shape) count *= s;
    std::vector<E> out(static_cast<std::size_t>(count));
    int anynul = 0;
    if (fits_read_img(file_.f, fits_type<E>::datatype, 1, count, nullptr, out.data(), &anynul, &st))
      fail("HDU " + hdu + ": cannot read its data: " + cfitsio_message(st));
    if constexpr (std::is_floating_point_v<E>) {
      // a value that does not fit E (a float64 > 3.4e38 read as float32) reads as inf
      for (std::size_t i = 0; i < out.size(); ++i)
        if (!std::isfinite(out[i]))
          fail("HDU " + hdu + ": value " + std::to_string(i) + " (0-based, C order) is not finite (NaN or inf, or " +
               "too large for " + (std::is_same_v<E, float> ? "float32" : "float64") + "); expected finite values");
    }
    return out;
  }

  static std::string where(const std::string& hdu) { return hdu.empty() ? "primary header" : "HDU " + hdu; }

 private:
  // every HDU's checksums, type and name, before anything is believed
  void verify_all() {
    int n = 0, st = 0;
    if (fits_get_num_hdus(file_.f, &n, &st)) fail("cannot count its HDUs: " + cfitsio_message(st));
    for (int k = 1; k <= n; ++k) {
      int type = 0;
      if (fits_movabs_hdu(file_.f, k, &type, &st))
        fail("HDU " + std::to_string(k - 1) + ": cannot read (truncated file?): " + cfitsio_message(st));
      std::string name = "PRIMARY";
      bool named = true;
      if (k > 1) {
        std::string v;
        char t;
        current_ = std::to_string(k - 1);
        named = raw("EXTNAME", v, t) && t == 'C';
        name = named ? text("EXTNAME") : "";
      }
      const std::string label = "HDU " + std::to_string(k - 1) + (named ? " (" + name + ")" : "");
      LONGLONG head = 0, data = 0, end = 0;
      if (fits_get_hduaddrll(file_.f, &head, &data, &end, &st))
        fail(label + ": cannot locate its data: " + cfitsio_message(st));
      if (end > size_)
        fail(label + ": truncated: its data ends at byte " + std::to_string(end) + ", the file at byte " +
             std::to_string(size_));
      int dataok = 0, hduok = 0;
      if (fits_verify_chksum(file_.f, &dataok, &hduok, &st))
        fail(label + ": cannot read its data (truncated file?): " + cfitsio_message(st));
      if (dataok == 0) fail(label + ": keyword DATASUM is missing (the data checksum is required)");
      if (dataok < 0) fail(label + ": the data checksum (DATASUM) does not match: the file was altered or damaged");
      if (hduok == 0) fail(label + ": keyword CHECKSUM is missing (the header and data checksum is required)");
      if (hduok < 0)
        fail(label + ": the header and data checksum (CHECKSUM) does not match: the file was altered or damaged");
      if (k == 1) {
        int naxis = 0;
        if (type != IMAGE_HDU || fits_get_img_dim(file_.f, &naxis, &st) || naxis != 0)
          fail("PRIMARY: expected a primary HDU without data (NAXIS = 0)");
        continue;
      }
      if (type != IMAGE_HDU) fail(label + ": expected an image extension");
      if (!named || !hdu_doc(name)) {
        std::string list;
        for (const auto& h : hdus) list += std::string(list.empty() ? "" : ", ") + "'" + h.name + "'";
        fail(label + ": unknown EXTNAME " + (named ? "'" + name + "'" : std::string("(none)")) +
             "; expected one of " + list);
      }
      if (index_.count(name)) fail(label + ": HDU " + name + " appears twice");
      index_[name] = k;
      order_.push_back(name);
    }
    current_.clear();
  }

  std::string path_;
  long long size_ = 0;
  Handle file_;
  std::map<std::string, int> index_;  // EXTNAME -> 1-based HDU number
  std::vector<std::string> order_;
  std::string current_;
};

// ---- writing ---------------------------------------------------------------------------

class Writer {
 public:
  Writer(const std::string& path, const std::string& tmp) : path_(path), tmp_(tmp) {
    fits_clear_errmsg();
    int st = 0;
    if (fits_create_diskfile(&file_.f, tmp.c_str(), &st)) {
      file_.f = nullptr;
      fail("cannot create the temporary file '" + tmp + "': " + cfitsio_message(st));
    }
  }
  ~Writer() {
    if (file_.f) {  // an error path: drop the partial file
      file_.close();
      fits_clear_errmsg();
      std::remove(tmp_.c_str());
    }
  }
  Writer(const Writer&) = delete;
  Writer& operator=(const Writer&) = delete;

  [[noreturn]] void fail(const std::string& what) const {
    throw std::runtime_error("save_calibration: '" + path_ + "': " + what);
  }
  void check(int st, const std::string& what) {
    if (st) fail(hdu_ + ": " + what + ": " + cfitsio_message(st));
  }

  void primary() {
    int st = 0;
    hdu_ = "PRIMARY";
    check(fits_create_img(file_.f, BYTE_IMG, 0, nullptr, &st), "cannot create");
    // cfitsio adds two COMMENT cards citing the FITS paper: drop them so that the
    // header is the Python writer's
    while (fits_delete_key(file_.f, "COMMENT", &st) == 0) {
    }
    if (st == KEY_NO_EXIST) st = 0, fits_clear_errmsg();
    check(st, "cannot edit the header");
  }

  void key(const char* k, long long v) {
    int st = 0;
    check(fits_write_key(file_.f, TLONGLONG, k, &v, key_comment(k), &st), std::string("keyword ") + k);
  }
  void key(const char* k, int v) { key(k, static_cast<long long>(v)); }
  void key(const char* k, const std::string& v, const char* comment = nullptr) {
    std::vector<char> buf(v.begin(), v.end());
    buf.push_back('\0');
    int st = 0;
    check(fits_write_key(file_.f, TSTRING, k, buf.data(), comment ? comment : key_comment(k), &st),
          std::string("keyword ") + k);
  }
  void flag(const char* k, bool v) {
    int x = v ? 1 : 0, st = 0;
    check(fits_write_key(file_.f, TLOGICAL, k, &x, key_comment(k), &st), std::string("keyword ") + k);
  }
  void real(const char* k, double v, const char* comment = nullptr) {
    int st = 0;
    check(fits_write_record(file_.f, real_card(k, v, comment ? comment : key_comment(k)).c_str(), &st),
          std::string("keyword ") + k);
  }

  /// Starts image extension `name` of `shape` (numpy order) and BITPIX `bitpix`.
  void start(const char* name, const std::vector<long long>& shape, int bitpix, int n = 0) {
    int st = 0;
    hdu_ = std::string("HDU ") + name;
    std::vector<LONGLONG> axes(shape.rbegin(), shape.rend());
    check(fits_create_imgll(file_.f, bitpix, static_cast<int>(axes.size()), axes.data(), &st), "cannot create");
    const HduDoc* doc = hdu_doc(name);
    key("EXTNAME", name, doc->comment);
    if (*doc->bunit) key("BUNIT", doc->bunit, "unit of the values");
    if (std::string(name) == "MASK_RE" || std::string(name) == "MASK_IM") {
      key("ORDER", "centred", "zero frequency at 0-based pixel N//2");
      for (const char* ax : {"1", "2"}) {
        key((std::string("CTYPE") + ax).c_str(), *ax == '1' ? "KX" : "KY", "focal-plane frequency [focal pixels]");
        real((std::string("CRPIX") + ax).c_str(), n / 2 + 1, "1-based pixel of frequency 0");
        real((std::string("CRVAL") + ax).c_str(), 0.0, "frequency there [focal pixels]");
        real((std::string("CDELT") + ax).c_str(), 1.0, "frequency step [focal pixels]");
      }
      key("CTYPE3", "CHANNEL", "mask channel");
      real("CRPIX3", 1.0, "1-based plane of channel 0");
      real("CRVAL3", 0.0, "channel there");
      real("CDELT3", 1.0, "channel step");
    }
  }

  /// Writes `count` values from element `first` (0-based) of the current extension,
  /// through a bounded buffer (cfitsio takes non-const arrays).
  template <class E>
  void values(const E* data, std::size_t count, std::size_t first = 0) {
    constexpr std::size_t chunk = 1 << 16;
    std::vector<E> buf(std::min(count, chunk));
    for (std::size_t i = 0; i < count; i += chunk) {
      const std::size_t m = std::min(chunk, count - i);
      std::copy(data + i, data + i + m, buf.begin());
      int st = 0;
      check(fits_write_img(file_.f, fits_type<E>::datatype, static_cast<LONGLONG>(first + i + 1),
                           static_cast<LONGLONG>(m), buf.data(), &st),
            "cannot write its data");
    }
  }

  /// CHECKSUM and DATASUM of the current HDU (after its header and data are complete).
  void seal() {
    int st = 0;
    check(fits_write_chksum(file_.f, &st), "cannot write CHECKSUM/DATASUM");
  }

  /// A whole extension: start, data, checksums.
  template <class E>
  void array(const char* name, const std::vector<long long>& shape, const std::vector<E>& data) {
    start(name, shape, fits_type<E>::bitpix);
    values(data.data(), data.size());
    seal();
  }

  /// Closes the temporary file and renames it to the target.
  void finish() {
    if (const int st = file_.close()) {
      const std::string msg = cfitsio_message(st);
      std::remove(tmp_.c_str());
      fail("cannot close the temporary file: " + msg);
    }
    std::error_code ec;
    std::filesystem::rename(tmp_, path_, ec);
    if (ec) {
      std::remove(tmp_.c_str());
      fail("cannot move the temporary file into place: " + ec.message());
    }
  }

 private:
  std::string path_, tmp_, hdu_;
  Handle file_;
};

[[noreturn]] inline void invalid(const std::string& what) {
  throw std::invalid_argument("save_calibration: " + what);
}

inline void finite(const std::vector<double>& v, const char* name) {
  for (double x : v)
    if (!std::isfinite(x)) invalid(std::string(name) + ": must be finite (found NaN or inf)");
}
template <class T>
void finite_t(const std::vector<T>& v, const char* name) {
  for (T x : v)
    if (!std::isfinite(x)) invalid(std::string(name) + ": must be finite (found NaN or inf)");
}

inline void finite_option(double v, const char* name) {
  if (!std::isfinite(v)) invalid(std::string(name) + ": must be finite (FITS headers hold no NaN or inf)");
}

inline void header_text(const std::string& v, const char* name) {
  bool ok = v.size() <= 68 && (v.empty() || v.back() != ' ');
  for (char ch : v) ok = ok && ch >= ' ' && ch <= '~';
  if (!ok)
    invalid(std::string(name) +
            ": expected at most 68 printable ASCII characters without trailing spaces (a FITS string keyword), got '" +
            v + "'");
}

inline std::string temporary_name(const std::string& path) {
  std::random_device rd;
  std::mt19937_64 gen((static_cast<std::uint64_t>(rd()) << 32) ^ rd());
  const char* hex = "0123456789abcdef";
  std::string s = path + ".";
  for (int i = 0; i < 12; ++i) s += hex[gen() & 15];
  return s + ".tmp";
}

}  // namespace calibration_detail

/// The calibration in the FITS file `path` (docs/calibration_file.md), R and the
/// references converted to T. Throws std::runtime_error naming the file and the HDU or
/// keyword when the file is missing, not FITS, truncated, fails a checksum, has another
/// FWFSFMT or an FWFSVER it does not know, lacks a required HDU, has an unknown or repeated one, or holds an
/// array whose type or shape disagrees with the primary header's sizes.
template <class T>
Calibration<T> load_calibration(const std::string& path) {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "load_calibration: T is float or double");
  using namespace calibration_detail;
  Reader r(path);
  r.select("");
  const long long ver = r.integer("FWFSVER", std::numeric_limits<long long>::min());
  if (ver < calibration_oldest_version || ver > calibration_version)
    r.fail("primary header: keyword FWFSVER: this reader knows versions " + std::to_string(calibration_oldest_version) +
           " to " + std::to_string(calibration_version) + ", the file has version " + std::to_string(ver));
  const std::string dtype = r.choice("DTYPE", {"float32", "float64"});
  const std::string seed = r.choice("SEED", {"mvm", "mvm-slopes", "pcured"});
  const long long n = r.integer("N", 2, max_grid);
  const long long nchan = r.integer("NCHAN", 1);
  const long long nimg = r.integer("NIMAGES", 0);
  const long long nsub = r.integer("NSUB", 1, max_subapertures);
  const long long grid = (nsub + 1) * (nsub + 1);
  const long long nact = r.integer("NACT", 1, grid);
  const long long nfrozen = ver >= 2 ? r.integer("NFROZEN", 0, nact) : 0;  // version 1: none
  std::map<std::string, bool> flags;
  for (const auto& o : optional_hdus) flags[o.hdu] = r.logical(o.key);
  if (nimg == 0 && (flags["SLOPE_X"] || flags["SLOPE_Y"]))
    r.fail("primary header: HASSLX/HASSLY = T need NIMAGES >= 1");
  const bool pcured = seed == "pcured";
  // the row-global operators (version 3; older files: the taps). A packed operator holds
  // at most each chord's n outputs times its 2 (2w + 1) n inputs
  long long row_width = -1, nrow[2] = {0, 0};
  if (pcured && ver >= 3) {
    row_width = r.integer("ROWWIDTH", -1, nsub - 1);
    const double dense_d = static_cast<double>(nsub) * nsub * nsub * 2.0 * (2.0 * row_width + 1.0);
    const long long dense = dense_d < 9e18 ? static_cast<long long>(dense_d) : std::numeric_limits<long long>::max();
    if (row_width >= 0) nrow[0] = r.integer("NROWX", 1, dense), nrow[1] = r.integer("NROWY", 1, dense);
  }
  std::vector<std::string> want = {"PUPIL", "MASK_RE", "MASK_IM", "WEIGHTS", "ACTIVE"};
  if (nimg) want.push_back("IMAGES");
  if (nfrozen) want.push_back("FROZEN");
  for (const auto& o : optional_hdus)
    if (flags[o.hdu]) want.push_back(o.hdu);
  for (const char* h : pcured ? std::vector<const char*>{"TAPS_X", "TAPS_Y", "REF_X", "REF_Y"}
                              : std::vector<const char*>{"R", "REF"})
    want.push_back(h);
  if (row_width >= 0) want.push_back("ROW_X"), want.push_back("ROW_Y");
  for (const auto& h : want)
    if (!r.has(h)) {
      std::string why;
      for (const auto& o : optional_hdus)
        if (h == o.hdu) why = std::string(" (") + o.key + " = T)";
      if (h == "FROZEN") why = " (NFROZEN = " + std::to_string(nfrozen) + ")";
      if (h == "ROW_X" || h == "ROW_Y") why = " (ROWWIDTH = " + std::to_string(row_width) + ")";
      r.fail("missing HDU " + h + why);
    }
  {
    std::vector<std::string> extra;
    for (const auto& h : r.names())
      if (std::find(want.begin(), want.end(), h) == want.end()) extra.push_back(h);
    std::sort(extra.begin(), extra.end());
    if (!extra.empty()) {
      std::string list;
      for (const auto& h : extra) list += (list.empty() ? "" : ", ") + h;
      r.fail("HDU " + list + ": not part of a '" + seed + "' calibration with this primary header");
    }
  }
  const std::size_t nn = static_cast<std::size_t>(n) * static_cast<std::size_t>(n);
  Calibration<T> cal;
  cal.n = static_cast<int>(n);
  cal.seed = seed == "mvm" ? SeedKind::MvmFullFrame : seed == "mvm-slopes" ? SeedKind::MvmSlopes : SeedKind::PCuReD;
  const int f8 = DOUBLE_IMG, ft = dtype == "float32" ? FLOAT_IMG : DOUBLE_IMG;
  // every keyword is read before the arrays
  const std::string name = r.text("MASKNAME");
  const std::string influence = r.choice("INFLUENC", {"bilinear", "gaussian"});
  cal.mirror.influence = influence == "gaussian" ? Influence::Gaussian : Influence::Bilinear;
  cal.mirror.coupling = r.real("COUPLING");
  if (cal.mirror.influence == Influence::Gaussian && !(cal.mirror.coupling > 0 && cal.mirror.coupling < 1))
    r.fail("primary header: keyword COUPLING: expected a value in (0, 1) for the gaussian influence, got " +
           real_text(cal.mirror.coupling));
  cal.mirror.regularisation = r.real("MIRREG", [](double x) { return x >= 0; }, "a value >= 0");
  {
    const auto shift_ok = [](double x) { return std::abs(x) <= max_mirror_shift; };
    const std::string what =
        "a shift of at most " + std::to_string(static_cast<long long>(max_mirror_shift)) + " pixels";
    if (ver >= 2) {  // version 1: the unshifted mirror
      cal.mirror.shift_y = r.real("MIRSHFTY", shift_ok, what.c_str());
      cal.mirror.shift_x = r.real("MIRSHFTX", shift_ok, what.c_str());
    }
  }
  long long rows = 0, cols = 0, ntx = 0, nty = 0, siglen = 0;
  if (pcured) {
    rows = r.integer("BOXROWS", 1);
    cols = r.integer("BOXCOLS", 1);
    ntx = r.integer("NTAPSX", 1);
    if (ntx % 2 == 0) r.fail("primary header: keyword NTAPSX: expected an odd length, got " + std::to_string(ntx));
    nty = r.integer("NTAPSY", 1);
    if (nty % 2 == 0) r.fail("primary header: keyword NTAPSY: expected an odd length, got " + std::to_string(nty));
    cal.domains = static_cast<int>(r.integer("DOMAINS", 1, std::numeric_limits<int>::max()));
  } else {
    siglen = r.integer("SIGLEN", 1);
    if (seed == "mvm" && siglen != n * n)
      r.fail("primary header: keyword SIGLEN: the full-frame MVM signal has N*N = " + std::to_string(n * n) +
             " values, got " + std::to_string(siglen));
  }
  auto& o = cal.options;
  constexpr long long int_max = std::numeric_limits<int>::max();
  // the ranges fwfs::Pipeline accepts, checked here so that the message names the keyword
  const auto non_negative = [](double x) { return x >= 0; };
  o.iterations = static_cast<int>(r.integer("ITERS", 0, max_iterations));
  o.alpha = r.real("ALPHA");
  o.prior = r.real("PRIOR", non_negative, "a weight >= 0");
  o.gain = r.real("GAIN", non_negative, "a gain >= 0");
  o.leak = r.real("LEAK", [](double x) { return x >= 0 && x <= 1; }, "a leak in [0, 1]");
  o.clip = r.real("CLIP", non_negative, "a stroke >= 0 (0: no clipping)");
  o.saturation = r.real("SATURATE", non_negative, "a level >= 0 (0: none)");
  o.max_saturated = r.real("MAXSAT", [](double x) { return x >= 0 && x <= 1; }, "a fraction in [0, 1]");
  o.telemetry = static_cast<int>(r.integer("TELEMTRY", 1, int_max));
  o.telemetry_frames = r.logical("TELFRAME");
  {
    // the ring is allocated when the pipeline is built: bound it, so that a damaged
    // count cannot ask for more memory than the machine has
    const long long per_record = (nact + (o.telemetry_frames ? n * n : 0)) * 4 + 128;
    if (o.telemetry > max_telemetry_bytes / per_record)
      r.fail("primary header: keyword TELEMTRY: " + std::to_string(o.telemetry) + " records of " +
             std::to_string(per_record) + " bytes exceed the telemetry ring's limit of " +
             std::to_string(max_telemetry_bytes >> 20) + " MiB; expected at most " +
             std::to_string(max_telemetry_bytes / per_record) + " records");
  }
  o.lock_factor = r.real("LOCKFAC", [](double x) { return x == 0 || x > 1; }, "0 (off) or a factor > 1");
  o.lock_frames = static_cast<int>(r.integer("LOCKFRM", 1, int_max));
  o.lock_memory = static_cast<int>(r.integer("LOCKMEM", 1, int_max));
  cal.fft.threads = static_cast<int>(r.integer("FFTTHRDS", 1, max_fft_threads));
  const std::string planner = r.choice("FFTPLAN", {"estimate", "measure", "patient", "exhaustive"});
  cal.fft.planner = planner == "estimate"  ? Planner::Estimate
                    : planner == "measure" ? Planner::Measure
                    : planner == "patient" ? Planner::Patient
                                           : Planner::Exhaustive;
  // the arrays
  cal.pupil = r.image<double>("PUPIL", {n, n}, f8, "(N, N)");
  for (const char* part : {"MASK_RE", "MASK_IM"}) {
    r.select(part);
    const std::string order = r.text("ORDER");
    if (order != "centred")
      r.fail(std::string("HDU ") + part + ": keyword ORDER: expected 'centred', got '" + order + "'");
  }
  const auto re = r.image<double>("MASK_RE", {nchan, n, n}, f8, "(NCHAN, N, N)");
  const auto im = r.image<double>("MASK_IM", {nchan, n, n}, f8, "(NCHAN, N, N)");
  MaskSet& ms = cal.masks;
  ms.n = cal.n;
  ms.name = name;
  const std::size_t un = static_cast<std::size_t>(n), shift = (un + 1) / 2;  // centred c -> FFT (c + shift) % n
  for (long long ch = 0; ch < nchan; ++ch) {
    std::vector<std::complex<double>> m(nn);
    const std::size_t base = static_cast<std::size_t>(ch) * nn;
    for (std::size_t y = 0; y < un; ++y) {
      const std::size_t fy = (y + shift) % un;
      for (std::size_t x = 0; x < un; ++x)
        m[fy * un + (x + shift) % un] = {re[base + y * un + x], im[base + y * un + x]};
    }
    ms.masks.push_back(std::move(m));
  }
  ms.weights = r.image<double>("WEIGHTS", {nchan}, f8, "(NCHAN,)");
  if (nimg) {
    const auto img = r.image<double>("IMAGES", {nimg, 2}, f8, "(NIMAGES, 2)");
    for (long long i = 0; i < nimg; ++i) ms.images.push_back({img[2 * i], img[2 * i + 1]});
  }
  if (flags["SLOPE_X"]) ms.slope_x = r.image<double>("SLOPE_X", {nimg}, f8, "(NIMAGES,)");
  if (flags["SLOPE_Y"]) ms.slope_y = r.image<double>("SLOPE_Y", {nimg}, f8, "(NIMAGES,)");
  cal.subapertures = static_cast<int>(nsub);
  cal.mirror.active = r.image<int>("ACTIVE", {nact}, LONG_IMG, "(NACT,)");
  for (std::size_t i = 0; i < cal.mirror.active.size(); ++i) {
    const int a = cal.mirror.active[i];
    if (a < 0 || a >= grid || (i && a <= cal.mirror.active[i - 1]))
      r.fail("HDU ACTIVE: expected strictly increasing indices in [0, " + std::to_string(grid) + ") ((NSUB + 1)^2)");
  }
  if (nfrozen) {
    cal.mirror.frozen = r.image<int>("FROZEN", {nfrozen}, LONG_IMG, "(NFROZEN,)");
    for (std::size_t i = 0; i < cal.mirror.frozen.size(); ++i) {
      const int a = cal.mirror.frozen[i];
      if ((i && a <= cal.mirror.frozen[i - 1]) ||
          !std::binary_search(cal.mirror.active.begin(), cal.mirror.active.end(), a))
        r.fail("HDU FROZEN: expected strictly increasing indices of active actuators (HDU ACTIVE), got " +
               std::to_string(a) + " at " + std::to_string(i));
    }
  }
  if (flags["BACKGRND"]) cal.background = r.image<double>("BACKGRND", {n, n}, f8, "(N, N)");
  if (flags["FLAT"]) cal.flat = r.image<double>("FLAT", {n, n}, f8, "(N, N)");
  if (flags["BADPIX"]) {
    cal.bad_pixels = r.image<std::uint8_t>("BADPIX", {n, n}, BYTE_IMG, "(N, N)");
    for (auto b : cal.bad_pixels)
      if (b > 1) r.fail("HDU BADPIX: expected values 0 (good) and 1 (bad)");
  }
  if (pcured) {
    cal.taps_x = r.image<double>("TAPS_X", {ntx}, f8, "(NTAPSX,)");
    cal.taps_y = r.image<double>("TAPS_Y", {nty}, f8, "(NTAPSY,)");
    cal.reference_x = r.image<T>("REF_X", {rows, cols}, ft, "(BOXROWS, BOXCOLS)");
    cal.reference_y = r.image<T>("REF_Y", {rows, cols}, ft, "(BOXROWS, BOXCOLS)");
    cal.row_width = static_cast<int>(row_width);
    if (row_width >= 0) {
      cal.row_x = r.image<double>("ROW_X", {nrow[0]}, f8, "(NROWX,)");
      cal.row_y = r.image<double>("ROW_Y", {nrow[1]}, f8, "(NROWY,)");
    }
  } else {
    cal.R = r.image<T>("R", {nact, siglen}, ft, "(NACT, SIGLEN)");
    cal.reference = r.image<T>("REF", {siglen}, ft, "(SIGLEN,)");
  }
  return cal;
}

/// Writes `cal` to the FITS file `path` (docs/calibration_file.md) in the layout that
/// load_calibration and Python's read_calibration read; R and the references in T.
/// An existing `path` is replaced only when `overwrite` is true. An empty
/// cal.mirror.active is written as the actuators the mirror takes from the pupil;
/// fields of the other seed kind are not written. PCuReD reference maps are the
/// subapertures x subapertures pupil box the pipeline requires. Throws
/// std::invalid_argument naming the field when the calibration is inconsistent,
/// std::runtime_error naming the file when writing fails (no partial file is left).
template <class T>
void save_calibration(const std::string& path, const Calibration<T>& cal, bool overwrite = false) {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "save_calibration: T is float or double");
  using namespace calibration_detail;
  // ---- the calibration's consistency, before any file is touched ----
  if (cal.n < 2 || cal.n > max_grid)
    invalid("n: expected a grid in [2, " + std::to_string(max_grid) + "], got " + std::to_string(cal.n));
  const long long n = cal.n;
  const std::size_t nn = static_cast<std::size_t>(n * n);
  if (cal.pupil.size() != nn) invalid("pupil: expected n*n = " + std::to_string(nn) + " values");
  finite(cal.pupil, "pupil");
  const MaskSet& ms = cal.masks;
  if (ms.n != cal.n) invalid("masks.n: expected the grid n = " + std::to_string(n) + ", got " + std::to_string(ms.n));
  if (ms.masks.empty()) invalid("masks.masks: expected at least one channel");
  for (const auto& m : ms.masks) {
    if (m.size() != nn) invalid("masks.masks: expected n*n = " + std::to_string(nn) + " values per channel");
    for (const auto& v : m)
      if (!std::isfinite(v.real()) || !std::isfinite(v.imag())) invalid("masks.masks: must be finite");
  }
  const long long nchan = static_cast<long long>(ms.masks.size());
  if (ms.weights.size() != ms.masks.size())
    invalid("masks.weights: expected one weight per channel (" + std::to_string(nchan) + ")");
  finite(ms.weights, "masks.weights");
  header_text(ms.name, "masks.name");
  const long long nimg = static_cast<long long>(ms.images.size());
  for (const auto* s : {&ms.slope_x, &ms.slope_y})
    if (!s->empty() && static_cast<long long>(s->size()) != nimg)
      invalid(std::string(s == &ms.slope_x ? "masks.slope_x" : "masks.slope_y") +
              ": expected one coefficient per image (" + std::to_string(nimg) + ") or none");
  std::vector<double> images;
  for (const auto& im : ms.images) images.push_back(im.dy), images.push_back(im.dx);
  finite(images, "masks.images");
  finite(ms.slope_x, "masks.slope_x");
  finite(ms.slope_y, "masks.slope_y");
  if (cal.subapertures < 1 || cal.subapertures > max_subapertures)
    invalid("subapertures: expected an integer in [1, " + std::to_string(max_subapertures) + "], got " +
            std::to_string(cal.subapertures));
  const long long nsub = cal.subapertures, grid = (nsub + 1) * (nsub + 1);
  const MirrorOptions& mo = cal.mirror;
  finite_option(mo.coupling, "mirror.coupling");
  finite_option(mo.regularisation, "mirror.regularisation");
  std::vector<int> active = mo.active;
  if (active.empty()) {
    MirrorOptions from_pupil = mo;
    from_pupil.active.clear();
    active = FriedDM<double>(cal.subapertures, cal.n, cal.pupil.data(), from_pupil).active();
  }
  for (std::size_t i = 0; i < active.size(); ++i)
    if (active[i] < 0 || active[i] >= grid || (i && active[i] <= active[i - 1]))
      invalid("mirror.active: expected strictly increasing indices in [0, " + std::to_string(grid) +
              ") ((subapertures + 1)^2, the command order)");
  const long long nact = static_cast<long long>(active.size());
  for (double v : {mo.shift_y, mo.shift_x})
    if (!(std::abs(v) <= max_mirror_shift))
      invalid("mirror.shift: expected finite values of at most " +
              std::to_string(static_cast<long long>(max_mirror_shift)) + " pixels");
  for (std::size_t i = 0; i < mo.frozen.size(); ++i)
    if ((i && mo.frozen[i] <= mo.frozen[i - 1]) || !std::binary_search(active.begin(), active.end(), mo.frozen[i]))
      invalid("mirror.frozen: expected strictly increasing indices of active actuators");
  const long long nfrozen = static_cast<long long>(mo.frozen.size());
  for (const auto* v : {&cal.background, &cal.flat})
    if (!v->empty() && v->size() != nn)
      invalid(std::string(v == &cal.background ? "background" : "flat") + ": expected n*n = " + std::to_string(nn) +
              " values or none");
  finite(cal.background, "background");
  finite(cal.flat, "flat");
  if (!cal.bad_pixels.empty() && cal.bad_pixels.size() != nn)
    invalid("bad_pixels: expected n*n = " + std::to_string(nn) + " flags or none");
  for (auto b : cal.bad_pixels)
    if (b > 1) invalid("bad_pixels: expected flags 0 (good) and 1 (bad)");
  const bool pcured = cal.seed == SeedKind::PCuReD;
  long long siglen = 0;
  if (pcured) {
    for (const auto* t : {&cal.taps_x, &cal.taps_y})
      if (t->size() % 2 == 0)
        invalid(std::string(t == &cal.taps_x ? "taps_x" : "taps_y") + ": expected an odd length, got " +
                std::to_string(t->size()));
    finite(cal.taps_x, "taps_x");
    finite(cal.taps_y, "taps_y");
    const std::size_t box = static_cast<std::size_t>(nsub * nsub);
    if (cal.reference_x.size() != box || cal.reference_y.size() != box)
      invalid("reference_x, reference_y: expected subapertures^2 = " + std::to_string(box) +
              " values each (the pupil box of the slope maps)");
    finite_t(cal.reference_x, "reference_x");
    finite_t(cal.reference_y, "reference_y");
    if (cal.domains < 1) invalid("domains: expected >= 1, got " + std::to_string(cal.domains));
    if (cal.row_width < -1 || cal.row_width >= nsub)
      invalid("row_width: expected -1 (the taps) or a width in [0, subapertures - 1], got " +
              std::to_string(cal.row_width));
    if (cal.row_width >= 0 && (cal.row_x.empty() || cal.row_y.empty()))
      invalid("row_x, row_y: expected the packed row-global operators (row_width >= 0)");
    if (cal.row_width < 0 && (!cal.row_x.empty() || !cal.row_y.empty()))
      invalid("row_x, row_y: expected none with the taps (row_width = -1)");
    finite(cal.row_x, "row_x");
    finite(cal.row_y, "row_y");
  } else {
    siglen = static_cast<long long>(cal.reference.size());
    if (siglen < 1) invalid("reference: expected the reference signal (at least one value)");
    if (cal.seed == SeedKind::MvmFullFrame && siglen != n * n)
      invalid("reference: the full-frame MVM signal has n*n = " + std::to_string(n * n) + " values, got " +
              std::to_string(siglen));
    if (static_cast<long long>(cal.R.size()) != nact * siglen)
      invalid("R: expected actuators x signal length = " + std::to_string(nact) + " x " + std::to_string(siglen) +
              " values, got " + std::to_string(cal.R.size()));
    finite_t(cal.R, "R");
    finite_t(cal.reference, "reference");
  }
  const PipelineOptions& o = cal.options;
  for (auto [v, name] : {std::pair<double, const char*>{o.alpha, "options.alpha"}, {o.prior, "options.prior"},
                         {o.gain, "options.gain"}, {o.leak, "options.leak"}, {o.clip, "options.clip"},
                         {o.saturation, "options.saturation"}, {o.max_saturated, "options.max_saturated"}})
    finite_option(v, name);
  if (cal.fft.threads < 1) invalid("fft.threads: expected >= 1, got " + std::to_string(cal.fft.threads));
  std::error_code ec;
  if (!overwrite && std::filesystem::exists(path, ec))
    throw std::runtime_error("save_calibration: '" + path + "' exists; pass overwrite = true to replace it");

  // ---- the file ----
  Writer w(path, temporary_name(path));
  w.primary();
  w.key("FWFSFMT", std::string(calibration_format));
  w.key("FWFSVER", calibration_version);
  w.key("DTYPE", std::string(dtype_name<T>()));
  w.key("SEED", std::string(to_string(cal.seed)));
  w.key("N", n);
  w.key("NCHAN", nchan);
  w.key("NIMAGES", nimg);
  w.key("NSUB", nsub);
  w.key("NACT", nact);
  if (pcured) {
    w.key("BOXROWS", nsub);
    w.key("BOXCOLS", nsub);
    w.key("NTAPSX", static_cast<long long>(cal.taps_x.size()));
    w.key("NTAPSY", static_cast<long long>(cal.taps_y.size()));
    w.key("DOMAINS", cal.domains);
    w.key("ROWWIDTH", cal.row_width);
    if (cal.row_width >= 0) {
      w.key("NROWX", static_cast<long long>(cal.row_x.size()));
      w.key("NROWY", static_cast<long long>(cal.row_y.size()));
    }
  } else {
    w.key("SIGLEN", siglen);
  }
  w.key("MASKNAME", ms.name);
  w.flag("HASSLX", !ms.slope_x.empty());
  w.flag("HASSLY", !ms.slope_y.empty());
  w.flag("HASBKG", !cal.background.empty());
  w.flag("HASFLAT", !cal.flat.empty());
  w.flag("HASBADPX", !cal.bad_pixels.empty());
  w.key("INFLUENC", std::string(mo.influence == Influence::Gaussian ? "gaussian" : "bilinear"));
  w.real("COUPLING", mo.coupling);
  w.real("MIRREG", mo.regularisation);
  w.real("MIRSHFTY", mo.shift_y);
  w.real("MIRSHFTX", mo.shift_x);
  w.key("NFROZEN", nfrozen);
  w.key("FFTTHRDS", cal.fft.threads);
  w.key("FFTPLAN", std::string(planner_name(cal.fft.planner)));
  w.key("ITERS", o.iterations);
  w.real("ALPHA", o.alpha);
  w.real("PRIOR", o.prior);
  w.real("GAIN", o.gain);
  w.real("LEAK", o.leak);
  w.real("CLIP", o.clip);
  w.real("SATURATE", o.saturation);
  w.real("MAXSAT", o.max_saturated);
  w.key("TELEMTRY", o.telemetry);
  w.flag("TELFRAME", o.telemetry_frames);
  w.real("LOCKFAC", o.lock_factor);
  w.key("LOCKFRM", o.lock_frames);
  w.key("LOCKMEM", o.lock_memory);
  w.seal();
  w.array("PUPIL", {n, n}, cal.pupil);
  // masks: FFT order -> centred order, one channel plane at a time
  const std::size_t un = static_cast<std::size_t>(n), half = un / 2;  // FFT i -> centred (i + n/2) % n
  std::vector<double> plane(nn);
  for (int part = 0; part < 2; ++part) {
    w.start(part ? "MASK_IM" : "MASK_RE", {nchan, n, n}, DOUBLE_IMG, cal.n);
    for (std::size_t ch = 0; ch < ms.masks.size(); ++ch) {
      const auto& m = ms.masks[ch];
      for (std::size_t y = 0; y < un; ++y) {
        const std::size_t cy = (y + half) % un;
        for (std::size_t x = 0; x < un; ++x) {
          const auto v = m[y * un + x];
          plane[cy * un + (x + half) % un] = part ? v.imag() : v.real();
        }
      }
      w.values(plane.data(), nn, ch * nn);
    }
    w.seal();
  }
  w.array("WEIGHTS", {nchan}, ms.weights);
  if (nimg) w.array("IMAGES", {nimg, 2}, images);
  if (!ms.slope_x.empty()) w.array("SLOPE_X", {nimg}, ms.slope_x);
  if (!ms.slope_y.empty()) w.array("SLOPE_Y", {nimg}, ms.slope_y);
  w.array("ACTIVE", {nact}, active);
  if (nfrozen) w.array("FROZEN", {nfrozen}, mo.frozen);
  if (!cal.background.empty()) w.array("BACKGRND", {n, n}, cal.background);
  if (!cal.flat.empty()) w.array("FLAT", {n, n}, cal.flat);
  if (!cal.bad_pixels.empty()) w.array("BADPIX", {n, n}, cal.bad_pixels);
  if (pcured) {
    w.array("TAPS_X", {static_cast<long long>(cal.taps_x.size())}, cal.taps_x);
    w.array("TAPS_Y", {static_cast<long long>(cal.taps_y.size())}, cal.taps_y);
    w.array("REF_X", {nsub, nsub}, cal.reference_x);
    w.array("REF_Y", {nsub, nsub}, cal.reference_y);
    if (cal.row_width >= 0) {
      w.array("ROW_X", {static_cast<long long>(cal.row_x.size())}, cal.row_x);
      w.array("ROW_Y", {static_cast<long long>(cal.row_y.size())}, cal.row_y);
    }
  } else {
    w.array("R", {nact, siglen}, cal.R);
    w.array("REF", {siglen}, cal.reference);
  }
  w.finish();
}

}  // namespace fwfs
