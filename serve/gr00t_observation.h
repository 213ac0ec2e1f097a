// GR00T's nested observation (Gr00tPolicy.check_observation's layout) read into the model's
// inputs by the mapping's "gr00t" keys: observation["video"][key] a uint8 (B, T, H, W, 3) array
// per camera, observation["state"][key] a float (B, T, D) array per state key (concatenated in
// order), observation["language"][key] a list (B) of lists (T) of strings. B must be 1 (one robot
// per request); of T frames the last one is used. Arrays in GR00T's encoding (gr00t_msgpack.h).
#pragma once
#include <string_view>
#include <vector>

#include "runtime/config.h"
#include "runtime/observation.h"
#include "serve/gr00t_msgpack.h"
#include "serve/mapping.h"
#include "serve/msgpack_doc.h"

namespace evla::serve {

class Gr00tObservationMapper {
 public:
  Gr00tObservationMapper(const Mapping& m, const ModelConfig& c);
  // Reads the observation map at node `obs` of `doc`. Throws evla::Error naming the key
  // ("video.front: ...", "state.eef: ...", "language.<key>: ..."): missing, not an array or the
  // wrong encoding, wrong dtype, rank or shape, B other than 1, T = 0, an image size other than
  // the model's, a state value not finite or outside float32, an empty or overlong instruction.
  // Keys the mapping does not name are ignored. The views stay valid while `doc`'s bytes do.
  void map(const MsgDocument& doc, uint32_t obs);
  Observation observation() const { return Observation{images_, state_, prompt_}; }
  std::string_view prompt_field() const { return k_.language; }  // "language.<key>", for errors
  ArrayForm form() const { return form_; }  // the encoding of the first camera's array (the reply's)

 private:
  Gr00tKeys k_;
  int height_, width_, state_dim_;
  std::vector<ImageView> images_;
  std::vector<float> state_;
  std::string_view prompt_;
  ArrayForm form_ = ArrayForm::Npy;
};

}  // namespace evla::serve
