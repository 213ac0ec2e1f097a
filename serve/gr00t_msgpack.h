// Isaac-GR00T's arrays in msgpack (gr00t.policy.server_client.MsgSerializer, N1.6 and later): an
// array is the map {"__ndarray_class__": true, "as_npy": <bin: the bytes np.save writes with
// allow_pickle=False>}, i.e. a whole .npy file (magic, a Python-literal header naming dtype,
// order and shape, then the C-order data). The decoder reads that header with a small strict
// parser (no evaluation), the dtypes of msgpack_numpy.h, at most 5 dimensions; the data stays a
// view into the message. Later GR00T clients (msgpack_numpy's packb) send the map
// {b"nd": true, b"type": "<f4", b"kind": b"", b"shape": [..], b"data": <bin>} instead: read too,
// and a reply can be written in either form (the one the request used). GR00T's N1.5 serialised
// requests with torch.save / pickle: such a payload is recognised and refused by name, never
// unpickled; so is msgpack_numpy's pickled object array (kind "O"). docs/SERVE.md, "GR00T".
#pragma once
#include <cstdint>
#include <span>
#include <string>
#include <string_view>

#include "serve/msgpack_doc.h"
#include "serve/msgpack_numpy.h"

namespace evla::serve {

constexpr int kGr00tMaxArrayRank = 5;          // a video (B, T, H, W, C)
constexpr size_t kMaxNpyHeaderBytes = 10000;   // numpy's own default (np.load max_header_size)

// Parses a .npy file (format 1.0, 2.0 or 3.0). Every error names `field`: bad magic or version,
// header longer than its limit or than the file, a header that is not the plain dict numpy
// writes, an unknown, big-endian or object dtype, Fortran order, rank above 5, a dimension above
// 2^40 or an overflowing size, data shorter or longer than the shape needs.
NdArray parse_npy(std::span<const uint8_t> file, std::string_view field);

enum class ArrayForm : uint8_t {
  Npy,           // {"__ndarray_class__": true, "as_npy": <.npy file>}
  MsgpackNumpy,  // {b"nd": true, b"type", b"kind", b"shape", b"data"}
};

// Decodes the GR00T array at node `i` in either form, which `form` receives (Error naming
// `field`; openpi's __ndarray__ map is named as such; an nd map with a pickled object, a
// structured dtype or a scalar where an array belongs is refused).
NdArray decode_gr00t_array(const MsgDocument& doc, uint32_t i, std::string_view field, ArrayForm* form = nullptr);

// Writes an array (a float32 chunk; a client's uint8 video) as a GR00T array. Npy: str keys, as_npy a .npy 1.0 file (its header
// padded to numpy's 64-byte alignment) holding the raw little-endian floats. MsgpackNumpy: bin
// keys, as msgpack_numpy writes them.
void pack_gr00t_array(Packer& pk, DType dtype, const void* data, std::span<const int64_t> shape,
                      ArrayForm form = ArrayForm::Npy);
inline void pack_gr00t_f32(Packer& pk, const float* data, std::span<const int64_t> shape, ArrayForm form = ArrayForm::Npy) {
  pack_gr00t_array(pk, DType::F32, data, shape, form);
}

// A non-empty description ("a pickle payload (protocol 4)", "a torch.save (zip) payload") when
// `bytes` is a pickle or torch.save stream rather than msgpack; "" otherwise. Unambiguous: a
// msgpack message starting with these bytes would be malformed (0x80 is an empty map, which
// cannot be followed by more bytes).
std::string pickle_payload(std::span<const uint8_t> bytes);

}  // namespace evla::serve
