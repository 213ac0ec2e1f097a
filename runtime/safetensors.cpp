// safetensors reader and writers. See docs/FORMATS.md ("Weights file") for the accepted subset and
// every check made at load.
#include "runtime/safetensors.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <utility>

#include "core/checked_input.h"
#include "core/error.h"
#include "core/f16.h"

static_assert(std::endian::native == std::endian::little,
              "the safetensors reader uses F32 data in place and needs a little-endian host");

namespace evla {

namespace {

using json = nlohmann::json;

std::string shape_str(const std::vector<int64_t>& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) {
    if (i) r += ", ";
    r += std::to_string(s[i]);
  }
  return r + "]";
}

const char* dtype_name(DType t) {
  switch (t) {
    case DType::F32: return "F32";
    case DType::F16: return "F16";
    case DType::BF16: return "BF16";
  }
  return "?";
}

// Names and messages carry the header's strings: bounded and printable.
[[noreturn]] void fail_file(const std::string& file, const std::string& msg) {
  throw Error(file + ": " + excerpt(msg, 600));
}
[[noreturn]] void fail_tensor(const std::string& file, const std::string& tensor,
                              const std::string& msg) {
  throw Error(file + ": tensor '" + excerpt(tensor, 120) + "': " + excerpt(msg, 600));
}

// A tensor with no elements still has an extent (the product of its non-zero dimensions) that
// loops over rows or columns walk: [2^40, 0] would spin for hours on nothing.
constexpr uint64_t kMaxEmptyExtent = uint64_t{1} << 24;

uint64_t read_u64_le(const uint8_t* p) {
  uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

std::string errno_str() { return std::strerror(errno); }

}  // namespace

// ---------------------------------------------------------------------------------------------
// SafeTensors

SafeTensors::~SafeTensors() {
  if (map_) {
    if (owned_copy_)
      std::free(map_);
    else
      ::munmap(map_, map_size_);
  }
}

SafeTensors::SafeTensors(SafeTensors&& o) noexcept
    : path_(std::move(o.path_)),
      map_(o.map_),
      map_size_(o.map_size_),
      owned_copy_(o.owned_copy_),
      data_area_(o.data_area_),
      infos_(std::move(o.infos_)),
      metadata_(std::move(o.metadata_)),
      converted_(std::move(o.converted_)) {
  o.map_ = nullptr;
  o.map_size_ = 0;
  o.owned_copy_ = false;
  o.data_area_ = nullptr;
}

SafeTensors& SafeTensors::operator=(SafeTensors&& o) noexcept {
  if (this != &o) {
    SafeTensors tmp(std::move(o));  // tmp takes o's file; our old one dies with tmp
    std::swap(path_, tmp.path_);
    std::swap(map_, tmp.map_);
    std::swap(map_size_, tmp.map_size_);
    std::swap(owned_copy_, tmp.owned_copy_);
    std::swap(data_area_, tmp.data_area_);
    std::swap(infos_, tmp.infos_);
    std::swap(metadata_, tmp.metadata_);
    std::swap(converted_, tmp.converted_);
  }
  return *this;
}

SafeTensors SafeTensors::open(const std::string& path) {
  SafeTensors st;
  st.path_ = path;
  // O_NONBLOCK: opening a FIFO must not wait for a writer; the mode check below refuses it.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) fail_file(path, "cannot open weights file: " + errno_str());
  struct stat sb {};
  if (::fstat(fd, &sb) != 0) {
    const std::string e = errno_str();
    ::close(fd);
    fail_file(path, "cannot stat weights file: " + e);
  }
  if (!S_ISREG(sb.st_mode)) {
    ::close(fd);
    fail_file(path, "not a regular file");
  }
  const size_t size = static_cast<size_t>(sb.st_size);
  if (size < 8) {
    ::close(fd);
    fail_file(path, "truncated file: " + std::to_string(size) +
                        " bytes, shorter than the 8-byte header length");
  }
  // MAP_PRIVATE with write permission: tensors are handed out as (non-const) float views; a stray
  // write then stays private to this process instead of faulting or touching the file.
  void* m = ::mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_PRIVATE, fd, 0);
  const std::string merr = errno_str();
  ::close(fd);
  if (m == MAP_FAILED) fail_file(path, "mmap failed: " + merr);
  st.map_ = m;
  st.map_size_ = size;
  st.owned_copy_ = false;
  st.parse(path);  // on throw, st's destructor unmaps
  return st;
}

size_t SafeTensors::release_pages(const void* p, size_t bytes) const {
  if (owned_copy_ || !map_ || bytes == 0) return 0;
  const auto map_begin = reinterpret_cast<uintptr_t>(map_);
  uintptr_t b = reinterpret_cast<uintptr_t>(p), e = b + bytes;
  if (b < map_begin || e > map_begin + map_size_) return 0;
  const auto page = static_cast<uintptr_t>(::sysconf(_SC_PAGESIZE));
  b = (b + page - 1) / page * page;  // pages shared with a neighbouring tensor stay
  e = e / page * page;
  if (e <= b) return 0;
  // The mapping is private: a page this process wrote would revert to the file's bytes. Nothing
  // writes weights (the model hands them out const); the packed copy was made before this.
  if (::madvise(reinterpret_cast<void*>(b), e - b, MADV_DONTNEED) != 0) return 0;
  return e - b;
}

SafeTensors SafeTensors::from_bytes(const uint8_t* data, size_t size, const std::string& source) {
  SafeTensors st;
  st.path_ = source;
  // malloc'd copy: 16-byte aligned, so a data area at an 8-aligned offset keeps F32 aligned.
  void* m = std::malloc(size ? size : 1);
  if (!m) fail_file(source, "out of memory copying " + std::to_string(size) + " bytes");
  if (size) std::memcpy(m, data, size);
  st.map_ = m;
  st.map_size_ = size;
  st.owned_copy_ = true;
  st.parse(source);
  return st;
}

void SafeTensors::parse(const std::string& src) {
  const auto* bytes = static_cast<const uint8_t*>(map_);
  const size_t size = map_size_;
  if (size < 8)
    fail_file(src, "truncated file: " + std::to_string(size) +
                       " bytes, shorter than the 8-byte header length");
  const uint64_t n = read_u64_le(bytes);
  if (n > size - 8)
    fail_file(src, "header length " + std::to_string(n) + " runs past the end of the file (" +
                       std::to_string(size) + " bytes, at most " + std::to_string(size - 8) +
                       " available for the header)");
  if (n == 0) fail_file(src, "malformed JSON header: the header is empty");
  const char* hbeg = reinterpret_cast<const char*>(bytes + 8);
  const char* hend = hbeg + n;
  data_area_ = bytes + 8 + n;
  const uint64_t data_size = size - 8 - n;

  // Duplicate top-level keys are an error (nlohmann would silently keep the last one).
  std::set<std::string> seen;
  std::string dup;
  json::parser_callback_t cb = [&](int depth, json::parse_event_t ev, json& parsed) {
    if (ev == json::parse_event_t::key && depth == 1) {
      const std::string k = parsed.get<std::string>();
      if (!seen.insert(k).second && dup.empty()) dup = k;
    }
    return true;
  };
  json h;
  // Nesting is bounded before parsing: later uses of the value (copies, dumps) recurse.
  check_json_depth(std::string_view(hbeg, static_cast<size_t>(n)), src + ": header");
  try {
    h = json::parse(hbeg, hend, cb, /*allow_exceptions=*/true, /*ignore_comments=*/false);
  } catch (const json::exception& e) {
    fail_file(src, std::string("malformed JSON header: ") + excerpt(e.what(), 300));
  }
  if (!h.is_object())
    fail_file(src, std::string("header is not a JSON object (found ") + h.type_name() + ")");
  if (!dup.empty()) fail_tensor(src, dup, "appears twice in the header");

  for (auto it = h.begin(); it != h.end(); ++it) {
    const std::string& name = it.key();
    const json& v = it.value();
    if (name == "__metadata__") {
      if (!v.is_object()) fail_file(src, "__metadata__ is not a JSON object");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string())
          fail_file(src, "__metadata__ entry '" + m.key() + "' is not a string (found " +
                             m.value().type_name() + ")");
        metadata_[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    if (name.empty()) fail_tensor(src, name, "empty tensor name");
    if (!v.is_object())
      fail_tensor(src, name, std::string("entry is not a JSON object (found ") + v.type_name() + ")");
    for (auto f = v.begin(); f != v.end(); ++f)
      if (f.key() != "dtype" && f.key() != "shape" && f.key() != "data_offsets")
        fail_tensor(src, name, "unknown field '" + f.key() +
                                   "' (expected dtype, shape, data_offsets)");
    TensorInfo ti;
    ti.name = name;
    // dtype
    auto d = v.find("dtype");
    if (d == v.end()) fail_tensor(src, name, "missing field 'dtype'");
    if (!d->is_string()) fail_tensor(src, name, "field 'dtype' is not a string");
    const std::string ds = d->get<std::string>();
    if (ds == "F32")
      ti.dtype = DType::F32;
    else if (ds == "F16")
      ti.dtype = DType::F16;
    else if (ds == "BF16")
      ti.dtype = DType::BF16;
    else
      fail_tensor(src, name, "unknown dtype '" + ds + "' (accepted: F32, F16, BF16)");
    // shape
    auto s = v.find("shape");
    if (s == v.end()) fail_tensor(src, name, "missing field 'shape'");
    if (!s->is_array()) fail_tensor(src, name, "field 'shape' is not an array");
    uint64_t numel = 1, extent = 1;
    bool overflow = false;
    for (const json& dim : *s) {
      if (dim.is_number_integer() && !dim.is_number_unsigned() && dim.get<int64_t>() < 0)
        fail_tensor(src, name, "negative dimension " + std::to_string(dim.get<int64_t>()) +
                                   " in shape " + json_excerpt(*s, 80));
      if (!dim.is_number_unsigned())
        fail_tensor(src, name, "shape " + json_excerpt(*s, 80) + " has a non-integer dimension");
      const uint64_t u = dim.get<uint64_t>();
      if (u > static_cast<uint64_t>(std::numeric_limits<int64_t>::max()))
        fail_tensor(src, name, "dimension " + std::to_string(u) + " too large");
      ti.shape.push_back(static_cast<int64_t>(u));
      if (u != 0 && numel > std::numeric_limits<uint64_t>::max() / u) overflow = true;
      numel *= u;
      if (u != 0) extent = extent > kMaxEmptyExtent ? extent : extent * std::min<uint64_t>(u, kMaxEmptyExtent + 1);
    }
    const uint64_t esz = dtype_size(ti.dtype);
    if (overflow || numel > std::numeric_limits<uint64_t>::max() / esz)
      fail_tensor(src, name, "shape " + shape_str(ti.shape) + " overflows the byte count");
    if (numel == 0 && extent > kMaxEmptyExtent)
      fail_tensor(src, name, "shape " + shape_str(ti.shape) + " has no elements but an extent of more than " +
                                 std::to_string(kMaxEmptyExtent) + " (the product of its non-zero dimensions)");
    const uint64_t nbytes = numel * esz;
    // data_offsets
    auto o = v.find("data_offsets");
    if (o == v.end()) fail_tensor(src, name, "missing field 'data_offsets'");
    if (!o->is_array() || o->size() != 2 || !(*o)[0].is_number_unsigned() ||
        !(*o)[1].is_number_unsigned())
      fail_tensor(src, name, "field 'data_offsets' must be [begin, end] with non-negative integers");
    ti.begin = (*o)[0].get<uint64_t>();
    ti.end = (*o)[1].get<uint64_t>();
    if (ti.end < ti.begin)
      fail_tensor(src, name, "data_offsets [" + std::to_string(ti.begin) + ", " +
                                 std::to_string(ti.end) + "] end before begin");
    if (ti.end - ti.begin != nbytes)
      fail_tensor(src, name, "byte range [" + std::to_string(ti.begin) + ", " +
                                 std::to_string(ti.end) + ") holds " +
                                 std::to_string(ti.end - ti.begin) + " bytes but shape " +
                                 shape_str(ti.shape) + " x " + dtype_name(ti.dtype) + " needs " +
                                 std::to_string(nbytes));
    if (ti.end > data_size)
      fail_tensor(src, name, "byte range [" + std::to_string(ti.begin) + ", " +
                                 std::to_string(ti.end) + ") runs past the end of the data area (" +
                                 std::to_string(data_size) + " bytes)");
    infos_.emplace(name, std::move(ti));
  }

  // Overlaps: sort the non-empty ranges by begin and compare neighbours.
  std::vector<const TensorInfo*> order;
  order.reserve(infos_.size());
  for (const auto& [k, ti] : infos_)
    if (ti.end > ti.begin) order.push_back(&ti);
  std::sort(order.begin(), order.end(), [](const TensorInfo* a, const TensorInfo* b) {
    return a->begin != b->begin ? a->begin < b->begin : a->name < b->name;
  });
  for (size_t i = 1; i < order.size(); ++i) {
    const TensorInfo* a = order[i - 1];
    const TensorInfo* b = order[i];
    if (b->begin < a->end)
      fail_file(src, "tensors '" + a->name + "' [" + std::to_string(a->begin) + ", " +
                         std::to_string(a->end) + ") and '" + b->name + "' [" +
                         std::to_string(b->begin) + ", " + std::to_string(b->end) +
                         ") have overlapping byte ranges");
  }

  // Convert F16/BF16 to F32 now; copy misaligned F32.
  for (const auto& [k, ti] : infos_) {
    const uint8_t* p = data_area_ + ti.begin;
    const size_t count = (ti.end - ti.begin) / dtype_size(ti.dtype);
    if (ti.dtype == DType::F32) {
      if (reinterpret_cast<uintptr_t>(p) % alignof(float) == 0) continue;
      std::vector<float> buf(count);
      if (count) std::memcpy(buf.data(), p, count * sizeof(float));
      converted_.emplace(k, std::move(buf));
    } else {
      std::vector<float> buf(count);
      const bool half = ti.dtype == DType::F16;
      for (size_t i = 0; i < count; ++i) {
        const uint16_t u = static_cast<uint16_t>(p[2 * i] | (p[2 * i + 1] << 8));
        buf[i] = half ? f16_to_f32(u) : bf16_to_f32(u);
      }
      converted_.emplace(k, std::move(buf));
    }
  }
}

bool SafeTensors::has(const std::string& name) const { return infos_.count(name) != 0; }

const TensorInfo& SafeTensors::info(const std::string& name) const {
  auto it = infos_.find(name);
  if (it == infos_.end())
    fail_tensor(path_, name, "missing from the weights file (" + std::to_string(infos_.size()) +
                                 " tensors present)");
  return it->second;
}

Tensor SafeTensors::get(const std::string& name, const std::vector<int64_t>& expected) const {
  const TensorInfo& ti = info(name);
  if (!expected.empty() && expected != ti.shape)
    fail_tensor(path_, name, "shape mismatch: expected " + shape_str(expected) + ", found " +
                                 shape_str(ti.shape));
  if (ti.shape.size() > static_cast<size_t>(Tensor::kMaxDims))
    fail_tensor(path_, name, "has " + std::to_string(ti.shape.size()) + " dimensions, more than " +
                                 std::to_string(Tensor::kMaxDims) + " supported");
  Tensor t;
  auto c = converted_.find(name);
  if (c != converted_.end())
    t.data = const_cast<float*>(c->second.data());
  else
    t.data = reinterpret_cast<float*>(const_cast<uint8_t*>(data_area_ + ti.begin));
  if (ti.shape.empty()) {  // a scalar is returned as a 1-element vector
    t.ndim = 1;
    t.shape[0] = 1;
    t.stride[0] = 1;
    return t;
  }
  t.ndim = static_cast<int>(ti.shape.size());
  int64_t st = 1;
  for (int i = t.ndim - 1; i >= 0; --i) {
    t.shape[i] = ti.shape[i];
    t.stride[i] = st;
    st *= ti.shape[i];
  }
  return t;
}

std::vector<std::string> SafeTensors::names() const {
  std::vector<std::string> r;
  r.reserve(infos_.size());
  for (const auto& [k, v] : infos_) r.push_back(k);
  return r;
}

// ---------------------------------------------------------------------------------------------
// Writers

namespace {

void write_impl(const std::string& path, const std::vector<NamedTensor>& tensors, DType dtype,
                const std::map<std::string, std::string>& metadata) {
  const size_t esz = dtype_size(dtype);
  json h = json::object();
  std::set<std::string> names;
  uint64_t off = 0;
  for (const NamedTensor& t : tensors) {
    if (t.name.empty() || t.name == "__metadata__")
      fail_tensor(path, t.name, "invalid tensor name for writing");
    if (!names.insert(t.name).second) fail_tensor(path, t.name, "written twice");
    uint64_t numel = 1;
    for (int64_t d : t.shape) {
      if (d < 0) fail_tensor(path, t.name, "negative dimension in shape " + shape_str(t.shape));
      numel *= static_cast<uint64_t>(d);
    }
    if (numel != t.data.size())
      fail_tensor(path, t.name, "shape " + shape_str(t.shape) + " needs " + std::to_string(numel) +
                                    " values, data has " + std::to_string(t.data.size()));
    const uint64_t nb = numel * esz;
    h[t.name] = {{"dtype", dtype_name(dtype)},
                 {"shape", t.shape},
                 {"data_offsets", {off, off + nb}}};
    off += nb;
  }
  if (!metadata.empty()) h["__metadata__"] = metadata;
  std::string header = h.dump();
  // Pad with spaces so the data area starts 8-byte aligned (allowed by the format).
  while ((8 + header.size()) % 8 != 0) header.push_back(' ');

  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  if (!f) fail_file(path, "cannot open for writing: " + errno_str());
  uint8_t len[8];
  uint64_t n = header.size();
  for (int i = 0; i < 8; ++i) len[i] = static_cast<uint8_t>(n >> (8 * i));
  f.write(reinterpret_cast<const char*>(len), 8);
  f.write(header.data(), static_cast<std::streamsize>(header.size()));
  std::vector<uint8_t> buf;
  for (const NamedTensor& t : tensors) {
    if (dtype == DType::F32) {
      f.write(reinterpret_cast<const char*>(t.data.data()),
              static_cast<std::streamsize>(t.data.size() * sizeof(float)));
    } else {
      buf.resize(t.data.size() * 2);
      for (size_t i = 0; i < t.data.size(); ++i) {
        const uint16_t u = dtype == DType::F16 ? f32_to_f16(t.data[i]) : f32_to_bf16(t.data[i]);
        buf[2 * i] = static_cast<uint8_t>(u & 0xff);
        buf[2 * i + 1] = static_cast<uint8_t>(u >> 8);
      }
      f.write(reinterpret_cast<const char*>(buf.data()), static_cast<std::streamsize>(buf.size()));
    }
  }
  f.flush();
  if (!f) fail_file(path, "write failed: " + errno_str());
}

}  // namespace

void write_safetensors(const std::string& path, const std::vector<NamedTensor>& tensors,
                       const std::map<std::string, std::string>& metadata) {
  write_impl(path, tensors, DType::F32, metadata);
}

void write_safetensors_dtype(const std::string& path, const std::vector<NamedTensor>& tensors,
                             DType dtype) {
  write_impl(path, tensors, dtype, {});
}

}  // namespace evla
