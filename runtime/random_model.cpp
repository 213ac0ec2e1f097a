#include "runtime/random_model.h"

#include <filesystem>
#include <fstream>

#include "core/error.h"
#include "runtime/safetensors.h"
#include "runtime/weights.h"

namespace evla {

std::vector<std::string> default_vocabulary() {
  return {"<unk>", "<pad>", "pick", "up", "the", "a", "cube", "and", "place", "it", "on", "onto",
          "plate", "stack", "red", "green", "blue", "yellow", "open", "close", "drawer", "top",
          "middle", "bottom", "move", "near", "to", "from", "conveyor", "belt", "center", "of",
          "object", "put", "in", "into", "can", "coke", "sponge", "apple", "bowl"};
}

void write_random_model(const ModelConfig& c, const std::string& dir, uint64_t seed) {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) throw Error(dir + ": cannot create directory: " + ec.message());
  const auto vocab = default_vocabulary();
  {
    std::ofstream f(fs::path(dir) / "config.json");
    f << config_to_json(c) << "\n";
    if (!f) throw Error(dir + "/config.json: cannot write");
  }
  {
    std::ofstream f(fs::path(dir) / "vocab.txt");
    for (const auto& w : vocab) f << w << "\n";
    if (!f) throw Error(dir + "/vocab.txt: cannot write");
  }
  write_safetensors((fs::path(dir) / "model.safetensors").string(),
                    random_weights(c, static_cast<int>(vocab.size()), seed),
                    {{"evla.random_seed", std::to_string(seed)}});
}

}  // namespace evla
