// A tiny built-in 5x7 bitmap font (digits, A-Z, a little punctuation) for labels on the PNG
// plots: the project has no text rendering library, and plots need only short labels.
#pragma once
#include <cstdint>

namespace evla::eval {

constexpr int kGlyphWidth = 5, kGlyphHeight = 7;
constexpr int kGlyphAdvance = kGlyphWidth + 1;  // one blank column between characters

// The glyph of c as 7 rows, top first; bit 4 of a row is its leftmost pixel. Lower-case letters
// use the upper-case glyphs; a character without a glyph gets '?'.
const uint8_t* glyph(char c);

}  // namespace evla::eval
