#include "eval/model_source.h"

#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "core/error.h"
#include "core/noise.h"
#include "runtime/random_model.h"
#include "runtime/safetensors.h"
#include "runtime/weights.h"

namespace evla::eval {

void ModelSource::add_options(CLI::App* app) {
  app->add_option("--model", model_dir, "model directory (config.json, model.safetensors, vocab.txt)");
  app->add_option("--config", config_path,
                  "a config.json: run it with random weights (shape benchmarks)");
  app->add_option("--weights-seed", weights_seed, "seed of the random weights for --config");
  app->add_option("--memory-limit", memory_limit_mib,
                  "MiB: refuse a --config whose weights need more (default: the physical memory)")
      ->check(CLI::NonNegativeNumber);
}

std::string ModelSource::resolve() const {
  if (!model_dir.empty() && !config_path.empty())
    throw Error("give either --model or --config, not both");
  if (!model_dir.empty()) return model_dir;
  if (config_path.empty()) throw Error("no model: give --model DIR or --config FILE");
  const ModelConfig c = load_config(config_path);
  // Before any allocation: a config of huge layers or widths fails here, naming the field.
  check_memory_limit(c, config_path,
                     memory_limit_mib > 0 ? static_cast<double>(memory_limit_mib) * 1048576.0 : physical_memory_bytes());
  return publish_random_model(c, weights_seed);
}

MemoryEstimate estimate_model_memory(const ModelConfig& c, int vocab_size) {
  // Parameters of the config with few layers, then each segment's per-layer count: no
  // allocation, and no loop over a huge layer count.
  static float dummy = 0.f;
  auto params = [&](int lv, int ll, int lh) {
    ModelConfig m = c;
    m.vision.layers = lv;
    m.llm.layers = ll;
    m.head.layers = lh;
    double n = 0;
    TensorGetter count = [&](const std::string&, const std::vector<int64_t>& shape) {
      double k = 1;
      for (int64_t d : shape) k *= static_cast<double>(d);
      n += k;
      return Tensor(&dummy, {1});
    };
    bind_weights_with(count, m, vocab_size, c.head.type == HeadType::DdimDit);
    return n;
  };
  const double base = params(1, 2, 1);
  struct Part {
    double bytes;
    std::string what;
  };
  auto per_layer = [&](const char* seg, int layers, double per, int width, int mlp) {
    char buf[256];
    std::snprintf(buf, sizeof(buf), "%s.layers (%d) x %.1f MiB per layer (%s.width %d, %s.mlp %d)", seg, layers,
                  4 * per / 1048576.0, seg, width, seg, mlp);
    return Part{4 * per * layers, buf};
  };
  const double pv = params(2, 2, 1) - base, pl = params(1, 3, 1) - base, ph = params(1, 2, 2) - base;
  const Part parts[] = {
      per_layer("vision", c.vision.layers, pv, c.vision.width, c.vision.mlp),
      per_layer("llm", c.llm.layers, pl, c.llm.width, c.llm.mlp),
      per_layer("head", c.head.layers, ph, c.head.width, c.head.mlp),
      {4 * (base - pv - 2 * pl - ph),
       "image (" + std::to_string(c.image.height) + "x" + std::to_string(c.image.width) +
           ": the patch and position embeddings, vision.width " + std::to_string(c.vision.width) + ")"},
  };
  MemoryEstimate e;
  const Part* top = &parts[0];
  for (const Part& p : parts) {
    e.bytes += p.bytes;
    if (p.bytes > top->bytes) top = &p;
  }
  e.driver = top->what;
  return e;
}

void check_memory_limit(const ModelConfig& c, const std::string& source, double limit_bytes) {
  const MemoryEstimate e = estimate_model_memory(c, static_cast<int>(default_vocabulary().size()));
  if (e.bytes <= limit_bytes) return;
  char buf[160];
  std::snprintf(buf, sizeof(buf), ": the weights need about %.1f GiB, more than the memory limit of %.0f MiB (--memory-limit); most of it: ",
                e.bytes / 1073741824.0, limit_bytes / 1048576.0);
  throw Error(source + buf + e.driver);
}

double physical_memory_bytes() {
  const long pages = ::sysconf(_SC_PHYS_PAGES), page = ::sysconf(_SC_PAGESIZE);
  return pages > 0 && page > 0 ? static_cast<double>(pages) * static_cast<double>(page) : 1e300;
}

std::string private_temp_root() {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::path base = fs::temp_directory_path(ec);
  if (ec) base = "/tmp";
  const std::string root = (base / ("evla-" + std::to_string(::geteuid()))).string();
  if (::mkdir(root.c_str(), 0700) != 0 && errno != EEXIST)
    throw Error(root + ": cannot create the private temp folder: " + std::strerror(errno));
  struct stat sb {};
  if (::lstat(root.c_str(), &sb) != 0)
    throw Error(root + ": cannot stat the private temp folder: " + std::strerror(errno));
  if (S_ISLNK(sb.st_mode) || !S_ISDIR(sb.st_mode) || sb.st_uid != ::geteuid() || (sb.st_mode & 077) != 0)
    throw Error(root + ": refusing to use it as the private temp folder: it must be a directory (not a "
                       "symlink) owned by this user with no group or other access (mode 0700)");
  return root;
}

std::string sanitize_name(const std::string& name) {
  std::string r;
  for (char ch : name.substr(0, 64)) {
    const bool ok = (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') ||
                    ch == '.' || ch == '_' || ch == '-';
    r += ok ? ch : '_';
  }
  if (r.empty()) r = "model";
  if (r[0] == '.') r[0] = '_';
  return r;
}

std::string random_model_path(const ModelConfig& c, uint64_t seed) {
  return private_temp_root() + "/random-" + sanitize_name(c.name) + "-" + std::to_string(seed);
}

std::string publish_random_model(const ModelConfig& c, uint64_t seed, const std::string& marker_text) {
  namespace fs = std::filesystem;
  const std::string final_dir = random_model_path(c, seed);
  std::string tmpl = private_temp_root() + "/.partial-XXXXXX";
  if (!::mkdtemp(tmpl.data())) throw Error(tmpl + ": mkdtemp failed: " + std::strerror(errno));
  const std::string tmp = tmpl;
  std::error_code ec;
  try {
    write_random_model(c, tmp, seed);
    if (!marker_text.empty()) {
      std::ofstream f(fs::path(tmp) / "evla-bench-complete");
      f << marker_text;
      f.flush();
      if (!f) throw Error(tmp + "/evla-bench-complete: cannot write");
    }
    // remove_all removes a link itself, never what it points to; rename replaces nothing that
    // is left, so the folder appears whole.
    fs::remove_all(final_dir, ec);
    if (ec) throw Error(final_dir + ": cannot remove the previous random model: " + ec.message());
    if (::rename(tmp.c_str(), final_dir.c_str()) != 0)
      throw Error(final_dir + ": cannot move the random model into place: " + std::strerror(errno));
  } catch (...) {
    fs::remove_all(tmp, ec);
    throw;
  }
  return final_dir;
}

OwnedObservation synthetic_observation(const Policy& p, uint64_t seed) {
  const ModelConfig& c = p.model().config();
  OwnedObservation o;
  o.pixels.resize(c.image.cameras);
  for (int cam = 0; cam < c.image.cameras; ++cam) {
    auto& px = o.pixels[cam];
    px.resize(static_cast<size_t>(c.image.height) * c.image.width * 3);
    for (int y = 0; y < c.image.height; ++y)
      for (int x = 0; x < c.image.width; ++x)
        for (int ch = 0; ch < 3; ++ch) {
          uint64_t r = splitmix64(seed * 7919 + ((uint64_t(cam) * 4096 + y) * 4096 + x) * 3 + ch);
          px[(size_t(y) * c.image.width + x) * 3 + ch] =
              static_cast<uint8_t>((x * 255 / c.image.width + y * 97 / c.image.height + (r & 31)) & 255);
        }
    o.views.push_back(ImageView{px.data(), c.image.height, c.image.width});
  }
  o.state.assign(c.norm.state_mean.begin(), c.norm.state_mean.end());
  for (size_t i = 0; i < o.state.size(); ++i) o.state[i] += 0.1f * c.norm.state_std[i];
  // An instruction from the model's own vocabulary (skipping <unk> and <pad>).
  const Tokenizer& t = p.tokenizer();
  int words = std::min(c.llm.max_text_tokens, 8);
  for (int i = 0; i < words && t.size() > 2; ++i)
    o.instruction += (i ? " " : "") + t.word(2 + (i * 5 + static_cast<int>(seed)) % (t.size() - 2));
  return o;
}

OwnedObservation load_observation(const std::string& path) {
  SafeTensors st = SafeTensors::open(path);
  OwnedObservation o;
  for (int cam = 0; st.has("input.image." + std::to_string(cam)); ++cam) {
    const TensorInfo& info = st.info("input.image." + std::to_string(cam));
    if (info.shape.size() != 3 || info.shape[2] != 3)
      throw Error(path + ": tensor 'input.image." + std::to_string(cam) + "' must be [H, W, 3]");
    Tensor im = st.get(info.name);
    std::vector<uint8_t> px(im.numel());
    for (int64_t i = 0; i < im.numel(); ++i) {
      float v = im.data[i];
      if (!(v >= 0.f && v <= 255.f))
        throw Error(path + ": tensor '" + info.name + "' has a value outside 0..255");
      px[i] = static_cast<uint8_t>(std::lround(v));
    }
    o.pixels.push_back(std::move(px));
    o.views.push_back(ImageView{nullptr, static_cast<int>(info.shape[0]), static_cast<int>(info.shape[1])});
  }
  for (size_t i = 0; i < o.pixels.size(); ++i) o.views[i].data = o.pixels[i].data();
  if (o.pixels.empty()) throw Error(path + ": no tensor 'input.image.0'");
  if (!st.has("input.state"))
    throw Error(path + ": observation: no tensor 'input.state' (the robot state, [state_dim])");
  Tensor s = st.get("input.state");
  o.state.assign(s.data, s.data + s.numel());
  auto it = st.metadata().find("instruction");
  if (it == st.metadata().end()) throw Error(path + ": metadata has no 'instruction'");
  o.instruction = it->second;
  return o;
}

}  // namespace evla::eval
