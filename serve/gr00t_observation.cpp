#include "serve/gr00t_observation.h"

#include <cmath>

#include "core/checked_input.h"
#include "core/error.h"
#include "serve/gr00t_msgpack.h"

namespace evla::serve {

namespace {

[[noreturn]] void fail(std::string_view field, const std::string& msg) { throw Error(excerpt(field, 160) + ": " + msg); }

// The modality map `name` of the observation (a map), or an Error naming it.
uint32_t modality(const MsgDocument& doc, uint32_t obs, const char* name, const char* what) {
  const uint32_t n = doc.find(obs, name, "observation");
  if (n == MsgDocument::kNone) fail(std::string("observation.") + name, std::string("missing key (a dict of ") + what + ")");
  if (doc.node(n).type != MsgType::Map)
    fail(std::string("observation.") + name, std::string("expected a dict of ") + what + ", got " + describe(doc, n));
  return n;
}

// B = 1 and T >= 1 of a (B, T, ...) array.
void check_batch(const NdArray& a, std::string_view field) {
  if (a.shape[0] != 1)
    fail(field, "batch size " + std::to_string(a.shape[0]) + " (shape " + a.shape_text() +
                    "): this server steps one robot per request, B must be 1");
  if (a.shape[1] < 1) fail(field, "no frames (T = 0 in shape " + a.shape_text() + ")");
}

// "[i]" (built in steps: GCC 12 warns falsely about "[" + std::to_string(i)).
std::string element(int64_t i) {
  std::string s = "[";
  s += std::to_string(i);
  s += ']';
  return s;
}

}  // namespace

Gr00tObservationMapper::Gr00tObservationMapper(const Mapping& m, const ModelConfig& c)
    : k_(m.gr00t), height_(c.image.height), width_(c.image.width), state_dim_(c.head.state_dim) {
  if (static_cast<int>(k_.video.size()) != c.image.cameras)
    throw Error("mapping: gr00t.video has " + std::to_string(k_.video.size()) + " key(s), the model has " +
                std::to_string(c.image.cameras) + " camera(s) (image.cameras)");
  int sum = 0;
  for (const KeyDim& s : k_.state) sum += s.dim;
  if (sum != state_dim_)
    throw Error("mapping: gr00t.state holds " + std::to_string(sum) + " values, the model's head.state_dim is " +
                std::to_string(state_dim_));
  // Field names for errors, made once (a request names them without allocating).
  for (std::string& v : k_.video) v = "video." + v;
  for (KeyDim& s : k_.state) s.key = "state." + s.key;
  k_.language = "language." + k_.language;
  images_.resize(k_.video.size());
  state_.resize(static_cast<size_t>(state_dim_));
}

void Gr00tObservationMapper::map(const MsgDocument& doc, uint32_t obs) {
  if (doc.node(obs).type != MsgType::Map)
    fail("observation", "expected a dict with video, state and language, got " + describe(doc, obs));
  const uint32_t video = modality(doc, obs, "video", "camera key -> uint8 (B, T, H, W, 3)");
  const uint32_t state = modality(doc, obs, "state", "state key -> float32 (B, T, D)");
  const uint32_t language = modality(doc, obs, "language", "language key -> [[instruction]]");

  for (size_t c = 0; c < k_.video.size(); ++c) {
    const std::string& field = k_.video[c];
    const uint32_t n = doc.find(video, std::string_view(field).substr(6), "observation.video");
    if (n == MsgDocument::kNone)
      fail(field, "missing key (camera " + std::to_string(c) + " of " + std::to_string(k_.video.size()) +
                      ", mapping gr00t.video)");
    ArrayForm form = ArrayForm::Npy;
    const NdArray a = decode_gr00t_array(doc, n, field, &form);
    if (c == 0) form_ = form;
    if (a.dtype != DType::U8) fail(field, std::string("dtype ") + dtype_name(a.dtype) + ", video must be |u1 (uint8 RGB)");
    if (a.rank != 5 || a.shape[4] != 3)
      fail(field, "shape " + a.shape_text() + ", expected (B, T, height, width, 3) = (1, T, " + std::to_string(height_) +
                      ", " + std::to_string(width_) + ", 3)");
    check_batch(a, field);
    if (a.shape[2] != height_ || a.shape[3] != width_)
      fail(field, std::to_string(a.shape[2]) + "x" + std::to_string(a.shape[3]) + " pixels, the model expects " +
                      std::to_string(height_) + "x" + std::to_string(width_) + " (height x width; resize on the client)");
    const size_t frame = size_t(height_) * size_t(width_) * 3;
    images_[c] = ImageView{a.data.data() + size_t(a.shape[1] - 1) * frame, height_, width_};
  }

  int64_t filled = 0;
  for (const KeyDim& s : k_.state) {
    const std::string& field = s.key;
    const uint32_t n = doc.find(state, std::string_view(field).substr(6), "observation.state");
    if (n == MsgDocument::kNone) fail(field, "missing key (mapping gr00t.state)");
    const NdArray a = decode_gr00t_array(doc, n, field);
    if (a.dtype != DType::F32 && a.dtype != DType::F64)
      fail(field, std::string("dtype ") + dtype_name(a.dtype) + ", the state must be <f4 (float32) or <f8");
    if (a.rank != 3 || a.shape[2] != s.dim)
      fail(field, "shape " + a.shape_text() + ", expected (B, T, D) = (1, T, " + std::to_string(s.dim) + ")");
    check_batch(a, field);
    const int64_t base = (a.shape[1] - 1) * s.dim;  // the last frame
    for (int64_t i = 0; i < s.dim; ++i) {
      const double x = a.value(base + i);
      if (!std::isfinite(x))
        fail(field, element(i) + " is " + (std::isnan(x) ? "NaN" : "infinite") + ": the state must be finite");
      const float f = static_cast<float>(x);
      if (!std::isfinite(f)) fail(field, element(i) + " = " + format_number(x) + " is outside the float32 range");
      state_[static_cast<size_t>(filled + i)] = f;
    }
    filled += s.dim;
  }

  const std::string& lf = k_.language;
  const uint32_t l = doc.find(language, std::string_view(lf).substr(9), "observation.language");
  if (l == MsgDocument::kNone) fail(lf, "missing key (the instruction; mapping gr00t.language)");
  // [[s]] (B = 1 lists of T strings: the last one), or [s] (B = 1).
  uint32_t s = l;
  if (doc.node(s).type != MsgType::Array)
    fail(lf, "expected a list (B) of lists (T) of strings, [[\"instruction\"]], got " + describe(doc, s));
  if (doc.node(s).count != 1)
    fail(lf, "batch size " + std::to_string(doc.node(s).count) + ": this server steps one robot per request, B must be 1");
  s = doc.first_child(s);
  if (doc.node(s).type == MsgType::Array) {
    const uint32_t t = doc.node(s).count;
    if (t == 0) fail(lf, "no instruction (T = 0)");
    uint32_t last = doc.first_child(s);
    for (uint32_t i = 1; i < t; ++i) last = doc.next(last);
    s = last;
  }
  if (doc.node(s).type != MsgType::Str) fail(lf, "expected a string (the instruction), got " + describe(doc, s));
  prompt_ = doc.bytes(s);
  if (prompt_.empty()) fail(lf, "empty instruction");
  if (prompt_.size() > max_prompt_bytes())
    fail(lf, std::to_string(prompt_.size()) + " bytes, more than the limit of " + std::to_string(max_prompt_bytes()));
}

}  // namespace evla::serve
