// oneDNN convolution spike for issue 14 (deliverable 1): times oneDNN's f32 convolution
// primitives (forward, backward data, backward weights) on GateNet's layer shapes.
//
// 3x3 kernels, stride 1, 'same' padding (1 on every side), no bias. Activations are NHWC
// (src, dst, diff_src, diff_dst fixed to format_tag::nhwc); the weights are created with
// format_tag::any, so oneDNN picks its layout, and are reordered from/to HWIO outside the
// timed loop. Built and run by benchmarks/onednn_spike.py; see that file for the command.
//
// Modes (one per run):
//   --check                 tiny shapes against a naive double-precision reference; one
//                           JSON line per shape and direction; exit 1 if any is off.
//   --io DIR --shape S      read DIR/x.f32 (NHWC), DIR/w.f32 (HWIO), DIR/dy.f32 (NHWC),
//                           write DIR/y.f32, DIR/dx.f32, DIR/dw.f32 (HWIO): for comparing
//                           with XLA on the same data.
//   --bench --shapes S,S..  median wall (and process-CPU) ms over --repeats timed calls
//                           after --warmup calls; one JSON line per shape and direction.
// S = NxHxWxCINxCOUT. --threads N pins the process to N CPUs of its affinity mask before
// oneDNN starts; the library's TBB runtime sizes its thread pool from that mask (0 = keep).
// Output lines starting with '{' are JSON, '#' lines are information.

#include <oneapi/dnnl/dnnl.hpp>

#include <sched.h>
#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

using namespace dnnl;
using tag = memory::format_tag;
using dt = memory::data_type;

namespace {

struct Shape {
  int n, h, w, ic, oc;
  std::string str() const {
    std::ostringstream s;
    s << n << "x" << h << "x" << w << "x" << ic << "x" << oc;
    return s.str();
  }
  size_t x_size() const { return size_t(n) * h * w * ic; }
  size_t y_size() const { return size_t(n) * h * w * oc; }
  size_t w_size() const { return size_t(9) * ic * oc; }
};

Shape parse_shape(const std::string& text) {
  Shape s{};
  if (std::sscanf(text.c_str(), "%dx%dx%dx%dx%d", &s.n, &s.h, &s.w, &s.ic, &s.oc) != 5 ||
      s.n <= 0 || s.h <= 0 || s.w <= 0 || s.ic <= 0 || s.oc <= 0)
    throw std::invalid_argument("bad shape '" + text + "' (expected NxHxWxCINxCOUT)");
  return s;
}

// oneDNN's own spelling of a blocked layout (as ONEDNN_VERBOSE prints it): logical dims
// a, b, c, d = O, I, H, W for weights; outer dims by decreasing stride, upper case when the
// dim is also blocked, then the inner blocks. HWIO is "cdba", OIhw16i16o is "ABcd16b16a".
std::string format_str(const memory::desc& md) {
  if (md.get_format_kind() != memory::format_kind::blocked) return "non-blocked";
  const memory::dims strides = md.get_strides();
  const memory::dims blks = md.get_inner_blks();
  const memory::dims idxs = md.get_inner_idxs();
  const int nd = md.get_ndims();
  std::vector<int> order(nd);
  for (int i = 0; i < nd; ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return strides[a] > strides[b]; });
  std::string out;
  for (int d : order) {
    bool blocked = std::find(idxs.begin(), idxs.end(), d) != idxs.end();
    out += char((blocked ? 'A' : 'a') + d);
  }
  for (size_t k = 0; k < blks.size(); ++k) out += std::to_string(blks[k]) + char('a' + idxs[k]);
  return out;
}

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

double cpu_ms() {
  timespec t;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  size_t m = v.size() / 2;
  return v.size() % 2 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

void write_to(const memory& m, const float* src, size_t count) {
  float* p = m.map_data<float>();
  std::memcpy(p, src, count * sizeof(float));
  m.unmap_data(p);
}

void read_from(const memory& m, float* dst, size_t count) {
  float* p = m.map_data<float>();
  std::memcpy(dst, p, count * sizeof(float));
  m.unmap_data(p);
}

// One convolution shape: primitive descriptors of the three directions, their memories,
// and the user-layout (HWIO) weights reordered into / out of oneDNN's chosen layouts.
struct Conv {
  engine& eng;
  stream& strm;
  Shape s;
  memory::desc x_md, y_md, w_user_md;
  convolution_forward::primitive_desc fwd_pd;
  convolution_backward_data::primitive_desc bwd_d_pd;
  convolution_backward_weights::primitive_desc bwd_w_pd;
  memory x, y, dx, dy, w_user, dw_user, w_fwd, w_bwd_d, dw;

  Conv(engine& e, stream& st, const Shape& shape) : eng(e), strm(st), s(shape) {
    const memory::dims x_dims = {s.n, s.ic, s.h, s.w}, y_dims = {s.n, s.oc, s.h, s.w};
    const memory::dims w_dims = {s.oc, s.ic, 3, 3}, stride = {1, 1}, pad = {1, 1};
    x_md = memory::desc(x_dims, dt::f32, tag::nhwc);
    y_md = memory::desc(y_dims, dt::f32, tag::nhwc);
    w_user_md = memory::desc(w_dims, dt::f32, tag::hwio);
    const memory::desc w_any(w_dims, dt::f32, tag::any);
    fwd_pd = convolution_forward::primitive_desc(eng, prop_kind::forward_training,
                                                 algorithm::convolution_direct, x_md, w_any, y_md,
                                                 stride, pad, pad);
    bwd_d_pd = convolution_backward_data::primitive_desc(eng, algorithm::convolution_direct, x_md,
                                                         w_any, y_md, stride, pad, pad, fwd_pd);
    bwd_w_pd = convolution_backward_weights::primitive_desc(
        eng, algorithm::convolution_direct, x_md, w_any, y_md, stride, pad, pad, fwd_pd);
    if (fwd_pd.src_desc() != x_md || fwd_pd.dst_desc() != y_md || bwd_d_pd.diff_src_desc() != x_md ||
        bwd_d_pd.diff_dst_desc() != y_md || bwd_w_pd.src_desc() != x_md || bwd_w_pd.diff_dst_desc() != y_md)
      throw std::runtime_error("oneDNN changed an NHWC activation layout");
    x = memory(x_md, eng);
    y = memory(y_md, eng);
    dx = memory(x_md, eng);
    dy = memory(y_md, eng);
    w_user = memory(w_user_md, eng);
    dw_user = memory(w_user_md, eng);
    w_fwd = memory(fwd_pd.weights_desc(), eng);
    w_bwd_d = memory(bwd_d_pd.weights_desc(), eng);
    dw = memory(bwd_w_pd.diff_weights_desc(), eng);
  }

  void set_inputs(const float* xs, const float* ws, const float* dys) {
    write_to(x, xs, s.x_size());
    write_to(w_user, ws, s.w_size());
    write_to(dy, dys, s.y_size());
    reorder(w_user, w_fwd).execute(strm, w_user, w_fwd);
    reorder(w_user, w_bwd_d).execute(strm, w_user, w_bwd_d);
    strm.wait();
  }

  // The three directions as closures (primitive creation happens here, outside any timing).
  std::function<void()> direction(const std::string& name) {
    if (name == "forward") {
      auto p = std::make_shared<convolution_forward>(fwd_pd);
      return [this, p] {
        p->execute(strm, {{DNNL_ARG_SRC, x}, {DNNL_ARG_WEIGHTS, w_fwd}, {DNNL_ARG_DST, y}});
        strm.wait();
      };
    }
    if (name == "input_grad") {
      auto p = std::make_shared<convolution_backward_data>(bwd_d_pd);
      return [this, p] {
        p->execute(strm, {{DNNL_ARG_DIFF_DST, dy}, {DNNL_ARG_WEIGHTS, w_bwd_d}, {DNNL_ARG_DIFF_SRC, dx}});
        strm.wait();
      };
    }
    if (name == "weight_grad") {
      auto p = std::make_shared<convolution_backward_weights>(bwd_w_pd);
      return [this, p] {
        p->execute(strm, {{DNNL_ARG_SRC, x}, {DNNL_ARG_DIFF_DST, dy}, {DNNL_ARG_DIFF_WEIGHTS, dw}});
        strm.wait();
      };
    }
    throw std::invalid_argument("unknown direction " + name);
  }

  void weight_grad_to_user() {
    reorder(dw, dw_user).execute(strm, dw, dw_user);
    strm.wait();
  }

  std::string impl(const std::string& name) const {
    if (name == "forward") return fwd_pd.impl_info_str();
    if (name == "input_grad") return bwd_d_pd.impl_info_str();
    return bwd_w_pd.impl_info_str();
  }

  std::string weight_format(const std::string& name) const {
    if (name == "forward") return format_str(fwd_pd.weights_desc());
    if (name == "input_grad") return format_str(bwd_d_pd.weights_desc());
    return format_str(bwd_w_pd.diff_weights_desc());
  }
};

const char* kDirections[] = {"forward", "input_grad", "weight_grad"};

std::vector<float> random_vector(size_t n, std::mt19937& rng) {
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::vector<float> v(n);
  for (auto& e : v) e = u(rng);
  return v;
}

// Naive references in double: NHWC activations, HWIO weights, 3x3, stride 1, pad 1.
void reference(const Shape& s, const std::vector<float>& x, const std::vector<float>& w,
               const std::vector<float>& dy, std::vector<double>& y, std::vector<double>& dx,
               std::vector<double>& dw) {
  y.assign(s.y_size(), 0.0);
  dx.assign(s.x_size(), 0.0);
  dw.assign(s.w_size(), 0.0);
  auto X = [&](int n, int h, int w_, int i) { return size_t(((size_t(n) * s.h + h) * s.w + w_) * s.ic + i); };
  auto Y = [&](int n, int h, int w_, int o) { return size_t(((size_t(n) * s.h + h) * s.w + w_) * s.oc + o); };
  auto W = [&](int kh, int kw, int i, int o) { return size_t(((kh * 3 + kw) * s.ic + i) * s.oc + o); };
  for (int n = 0; n < s.n; ++n)
    for (int h = 0; h < s.h; ++h)
      for (int w_ = 0; w_ < s.w; ++w_)
        for (int kh = 0; kh < 3; ++kh)
          for (int kw = 0; kw < 3; ++kw) {
            int ih = h + kh - 1, iw = w_ + kw - 1;
            if (ih < 0 || ih >= s.h || iw < 0 || iw >= s.w) continue;
            for (int i = 0; i < s.ic; ++i)
              for (int o = 0; o < s.oc; ++o) {
                double wv = w[W(kh, kw, i, o)], xv = x[X(n, ih, iw, i)], gv = dy[Y(n, h, w_, o)];
                y[Y(n, h, w_, o)] += xv * wv;
                dx[X(n, ih, iw, i)] += gv * wv;
                dw[W(kh, kw, i, o)] += xv * gv;
              }
          }
}

// max |got - ref| / max(|ref|, 1e-30): float32 round-off of a sum of K products is ~K * 6e-8
// of the largest term at worst; the tiny shapes here have K <= 9 * 32 or 2 * 9 * 9 * 4.
double rel_error(const std::vector<float>& got, const std::vector<double>& ref) {
  double err = 0, scale = 1e-30;
  for (size_t k = 0; k < ref.size(); ++k) {
    err = std::max(err, std::fabs(got[k] - ref[k]));
    scale = std::max(scale, std::fabs(ref[k]));
  }
  return err / scale;
}

void run_all(Conv& c, std::vector<float>& y, std::vector<float>& dx, std::vector<float>& dw) {
  for (const char* d : kDirections) c.direction(d)();
  c.weight_grad_to_user();
  y.resize(c.s.y_size());
  dx.resize(c.s.x_size());
  dw.resize(c.s.w_size());
  read_from(c.y, y.data(), y.size());
  read_from(c.dx, dx.data(), dx.size());
  read_from(c.dw_user, dw.data(), dw.size());
}

int check(engine& eng, stream& strm) {
  const Shape shapes[] = {{2, 5, 7, 3, 16}, {3, 6, 5, 16, 32}, {2, 4, 9, 32, 16}, {1, 3, 3, 5, 7}, {2, 1, 4, 3, 1}};
  const double tol = 1e-5;
  std::mt19937 rng(1234);
  bool ok = true;
  for (const Shape& s : shapes) {
    auto x = random_vector(s.x_size(), rng), w = random_vector(s.w_size(), rng), dy = random_vector(s.y_size(), rng);
    std::vector<double> ry, rdx, rdw;
    reference(s, x, w, dy, ry, rdx, rdw);
    Conv c(eng, strm, s);
    c.set_inputs(x.data(), w.data(), dy.data());
    std::vector<float> y, dx, dw;
    run_all(c, y, dx, dw);
    const double errs[] = {rel_error(y, ry), rel_error(dx, rdx), rel_error(dw, rdw)};
    for (int k = 0; k < 3; ++k) {
      bool pass = errs[k] <= tol;
      ok = ok && pass;
      std::printf("{\"mode\": \"check\", \"shape\": \"%s\", \"direction\": \"%s\", \"max_rel_error\": %.3e, "
                  "\"tolerance\": %.0e, \"pass\": %s, \"weight_format\": \"%s\", \"impl\": \"%s\"}\n",
                  s.str().c_str(), kDirections[k], errs[k], tol, pass ? "true" : "false",
                  c.weight_format(kDirections[k]).c_str(), c.impl(kDirections[k]).c_str());
    }
  }
  std::printf("# check %s\n", ok ? "passed" : "FAILED");
  return ok ? 0 : 1;
}

std::vector<float> read_file(const std::string& path, size_t count) {
  std::ifstream f(path, std::ios::binary);
  if (!f) throw std::runtime_error("cannot read " + path);
  std::vector<float> v(count);
  f.read(reinterpret_cast<char*>(v.data()), std::streamsize(count * sizeof(float)));
  if (f.gcount() != std::streamsize(count * sizeof(float)) || f.peek() != EOF)
    throw std::runtime_error(path + " does not hold " + std::to_string(count) + " float32 values");
  return v;
}

void write_file(const std::string& path, const std::vector<float>& v) {
  std::ofstream f(path, std::ios::binary);
  f.write(reinterpret_cast<const char*>(v.data()), std::streamsize(v.size() * sizeof(float)));
  if (!f) throw std::runtime_error("cannot write " + path);
}

int io(engine& eng, stream& strm, const std::string& dir, const Shape& s) {
  auto x = read_file(dir + "/x.f32", s.x_size()), w = read_file(dir + "/w.f32", s.w_size()),
       dy = read_file(dir + "/dy.f32", s.y_size());
  Conv c(eng, strm, s);
  c.set_inputs(x.data(), w.data(), dy.data());
  std::vector<float> y, dx, dw;
  run_all(c, y, dx, dw);
  write_file(dir + "/y.f32", y);
  write_file(dir + "/dx.f32", dx);
  write_file(dir + "/dw.f32", dw);
  std::printf("{\"mode\": \"io\", \"shape\": \"%s\", \"dir\": \"%s\"}\n", s.str().c_str(), dir.c_str());
  return 0;
}

int bench(engine& eng, stream& strm, const std::vector<Shape>& shapes, int warmup, int repeats, int threads) {
  std::mt19937 rng(0);
  for (const Shape& s : shapes) {
    auto x = random_vector(s.x_size(), rng), w = random_vector(s.w_size(), rng), dy = random_vector(s.y_size(), rng);
    Conv c(eng, strm, s);
    c.set_inputs(x.data(), w.data(), dy.data());
    for (const char* d : kDirections) {
      auto call = c.direction(d);
      for (int k = 0; k < warmup; ++k) call();
      std::vector<double> wall, cpu;
      for (int k = 0; k < repeats; ++k) {
        double t0 = now_ms(), c0 = cpu_ms();
        call();
        double c1 = cpu_ms(), t1 = now_ms();
        wall.push_back(t1 - t0);
        cpu.push_back(c1 - c0);
      }
      double reorder_ms = 0;
      if (std::string(d) == "weight_grad") {  // the diff-weights reorder back to HWIO, not in the timings above
        std::vector<double> r;
        for (int k = 0; k < 5; ++k) {
          double t0 = now_ms();
          c.weight_grad_to_user();
          r.push_back(now_ms() - t0);
        }
        reorder_ms = median(r);
      }
      std::printf("{\"mode\": \"bench\", \"shape\": \"%s\", \"direction\": \"%s\", \"threads\": %d, "
                  "\"median_ms\": %.4f, \"min_ms\": %.4f, \"median_cpu_ms\": %.4f, \"repeats\": %d, \"warmup\": %d, "
                  "\"weight_format\": \"%s\", \"impl\": \"%s\", \"reorder_to_hwio_ms\": %.4f}\n",
                  s.str().c_str(), d, threads, median(wall), *std::min_element(wall.begin(), wall.end()),
                  median(cpu), repeats, warmup, c.weight_format(d).c_str(), c.impl(d).c_str(), reorder_ms);
      std::fflush(stdout);
    }
  }
  return 0;
}

// Keep the first n CPUs of the current affinity mask; returns how many the process has.
int pin_threads(int n) {
  cpu_set_t set;
  CPU_ZERO(&set);
  if (sched_getaffinity(0, sizeof(set), &set) != 0) throw std::runtime_error("sched_getaffinity failed");
  int have = CPU_COUNT(&set);
  if (n <= 0) return have;
  if (n > have) throw std::invalid_argument("--threads " + std::to_string(n) + " but only " + std::to_string(have) + " CPUs are allowed");
  cpu_set_t keep;
  CPU_ZERO(&keep);
  for (int cpu = 0, kept = 0; cpu < CPU_SETSIZE && kept < n; ++cpu)
    if (CPU_ISSET(cpu, &set)) {
      CPU_SET(cpu, &keep);
      ++kept;
    }
  if (sched_setaffinity(0, sizeof(keep), &keep) != 0) throw std::runtime_error("sched_setaffinity failed");
  return n;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    std::string mode, io_dir, shape_text, shapes_text = "32x120x160x3x16,32x60x80x16x32,32x30x40x32x16";
    int threads = 0, warmup = 3, repeats = 15;
    for (int k = 1; k < argc; ++k) {
      std::string a = argv[k];
      auto value = [&]() -> std::string {
        if (k + 1 >= argc) throw std::invalid_argument(a + " needs a value");
        return argv[++k];
      };
      if (a == "--check" || a == "--bench") mode = a.substr(2);
      else if (a == "--io") { mode = "io"; io_dir = value(); }
      else if (a == "--shape") shape_text = value();
      else if (a == "--shapes") shapes_text = value();
      else if (a == "--threads") threads = std::stoi(value());
      else if (a == "--warmup") warmup = std::stoi(value());
      else if (a == "--repeats") repeats = std::stoi(value());
      else throw std::invalid_argument("unknown argument " + a);
    }
    if (mode.empty()) throw std::invalid_argument("give one of --check, --bench, --io DIR");
    if (repeats < 1 || warmup < 0) throw std::invalid_argument("--repeats must be >= 1 and --warmup >= 0");
    int cpus = pin_threads(threads);  // before the first oneDNN call starts TBB

    const version_t* v = version();
    engine eng(engine::kind::cpu, 0);
    stream strm(eng);
    std::printf("{\"mode\": \"info\", \"onednn\": \"%d.%d.%d\", \"hash\": \"%s\", \"cpu_runtime\": %u, "
                "\"threads\": %d, \"cpus_allowed\": %d}\n",
                v->major, v->minor, v->patch, v->hash, v->cpu_runtime, threads, cpus);
    if (mode == "check") return check(eng, strm);
    if (mode == "io") {
      if (shape_text.empty()) throw std::invalid_argument("--io needs --shape");
      return io(eng, strm, io_dir, parse_shape(shape_text));
    }
    std::vector<Shape> shapes;
    std::stringstream ss(shapes_text);
    for (std::string item; std::getline(ss, item, ',');) shapes.push_back(parse_shape(item));
    return bench(eng, strm, shapes, warmup, repeats, threads > 0 ? threads : cpus);
  } catch (const dnnl::error& e) {
    std::fprintf(stderr, "error: oneDNN: %s (status %d)\n", e.what(), int(e.status));
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 2;
  }
}
