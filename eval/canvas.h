// An RGB raster canvas with the few primitives the PNG plots need: pixels, filled rectangles,
// one-pixel lines and 5x7 bitmap text (eval/bitmap_font.h). Everything outside the canvas
// is clipped, so callers may draw past its edges.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace evla::eval {

struct Rgb {
  uint8_t r = 0, g = 0, b = 0;
  bool operator==(const Rgb&) const = default;
};

class Canvas {
 public:
  Canvas(int width, int height, Rgb background = {255, 255, 255});
  int width() const { return w_; }
  int height() const { return h_; }
  // The pixel at (x, y); y grows downwards. Precondition: inside the canvas.
  Rgb at(int x, int y) const;
  void set(int x, int y, Rgb c);
  // Rectangle [x, x + w) x [y, y + h).
  void fill_rect(int x, int y, int w, int h, Rgb c);
  // Line from (x0, y0) to (x1, y1), both ends included (Bresenham).
  void line(int x0, int y0, int x1, int y1, Rgb c);
  // Text with its top-left corner at (x, y), each font pixel drawn as scale x scale pixels.
  // Returns the x just after the last character.
  int text(int x, int y, const std::string& s, Rgb c, int scale = 1);
  static int text_width(const std::string& s, int scale = 1);
  const uint8_t* rgb() const { return px_.data(); }
  void write_png(const std::string& path) const;

 private:
  int w_, h_;
  std::vector<uint8_t> px_;
};

}  // namespace evla::eval
