// Episode recording: NPY v1 files (numpy.load reads them with no extra package), episode.json,
// PNG frames and contact sheets (stb_image_write).
#pragma once
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "sim/runner.h"

namespace evla::sim {

// Writes an NPY v1 array. descr: "|u1" (uint8), "<f4" (float32), "<f8" (float64).
void write_npy(const std::string& path, const std::string& descr, const std::vector<size_t>& shape, const void* data,
               size_t bytes);
void write_png(const std::string& path, int width, int height, const uint8_t* rgb);
// Grid of frames (each w x h RGB), `cols` per row; missing cells are black.
void write_contact_sheet(const std::string& path, const std::vector<const uint8_t*>& frames, int w, int h, int cols);

struct RecordInfo {
  std::string instruction;
  int image_size = 64;
  int horizon = 16;
  int execute_actions = 8;
  double action_noise_m = 0;  // DART noise of the recording (episode.json key only when > 0)
  std::string labels;         // "" (the chunks are the executed ones) or who labelled them ("expert")
  bool label_every_tick = false;  // records at every tick, not only at calls (episode.json key only when true)
  std::string latency;
  std::string profile;
  std::optional<Perturbation> perturbation;  // the perturbed variant's event (episode.json "perturbation")
};

// Writes DIR/episode.json; with npy = true also images.npy [T,H,W,3] u1, wrist.npy (if recorded),
// state.npy [T,8] f4, actions.npy [T,7] f4, chunks.npy [T,K,7] f4, time.npy [T] f8, latency.npy [T] f8.
void write_episode(const std::string& dir, const EpisodeResult& r, const RecordInfo& info, bool npy);
// episode.json content (also used for the per-episode metrics).
std::string episode_json(const EpisodeResult& r, const RecordInfo& info);

// Checks that `dir` exists or can be created and is writable; throws SimError with the reason.
void ensure_writable_dir(const std::string& dir);

}  // namespace evla::sim
