#pragma once
// A small strict JSON reader and writer, enough for safetensors headers: objects, arrays, strings (with
// escapes, \u included), integers and numbers, true/false/null. Malformed text is a pprl::IoError that gives
// the byte offset; duplicate object keys are an error too.
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "pprl/core/error.hpp"

namespace pprl::io {

/// A parsed JSON value.
struct Json {
  using Object = std::map<std::string, Json>;
  using Array = std::vector<Json>;
  std::variant<std::nullptr_t, bool, std::int64_t, double, std::string, std::shared_ptr<Array>, std::shared_ptr<Object>>
      value = nullptr;

  bool is_object() const { return std::holds_alternative<std::shared_ptr<Object>>(value); }
  bool is_array() const { return std::holds_alternative<std::shared_ptr<Array>>(value); }
  bool is_string() const { return std::holds_alternative<std::string>(value); }
  bool is_int() const { return std::holds_alternative<std::int64_t>(value); }
  const Object& object() const { return *std::get<std::shared_ptr<Object>>(value); }
  const Array& array() const { return *std::get<std::shared_ptr<Array>>(value); }
  const std::string& string() const { return std::get<std::string>(value); }
  std::int64_t integer() const { return std::get<std::int64_t>(value); }
};

namespace detail {
class JsonParser {
 public:
  JsonParser(std::string_view text, std::string_view source) : s_(text), source_(source) {}
  Json parse_document() {
    Json v = parse_value(0);
    skip_ws();
    if (i_ != s_.size()) fail("trailing characters after the JSON value");
    return v;
  }

 private:
  [[noreturn]] void fail(const std::string& what) const {
    throw IoError(pprl::detail::cat(source_, ": malformed JSON header at byte ", i_, ": ", what));
  }
  void skip_ws() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\t' || s_[i_] == '\n' || s_[i_] == '\r')) ++i_;
  }
  char peek() {
    skip_ws();
    if (i_ >= s_.size()) fail("unexpected end");
    return s_[i_];
  }
  void expect(char c) {
    if (peek() != c) fail(std::string("expected '") + c + "'");
    ++i_;
  }
  Json parse_value(int depth) {
    if (depth > 64) fail("nesting too deep");
    const char c = peek();
    Json v;
    if (c == '{') {
      ++i_;
      auto obj = std::make_shared<Json::Object>();
      if (peek() == '}') {
        ++i_;
      } else {
        for (;;) {
          if (peek() != '"') fail("expected a string key");
          std::string key = parse_string();
          expect(':');
          Json item = parse_value(depth + 1);
          if (!obj->emplace(key, std::move(item)).second) fail("duplicate key \"" + key + "\"");
          const char d = peek();
          ++i_;
          if (d == '}') break;
          if (d != ',') fail("expected ',' or '}'");
        }
      }
      v.value = obj;
    } else if (c == '[') {
      ++i_;
      auto arr = std::make_shared<Json::Array>();
      if (peek() == ']') {
        ++i_;
      } else {
        for (;;) {
          arr->push_back(parse_value(depth + 1));
          const char d = peek();
          ++i_;
          if (d == ']') break;
          if (d != ',') fail("expected ',' or ']'");
        }
      }
      v.value = arr;
    } else if (c == '"') {
      v.value = parse_string();
    } else if (c == 't' || c == 'f' || c == 'n') {
      for (std::string_view word : {std::string_view("true"), std::string_view("false"), std::string_view("null")}) {
        if (s_.substr(i_, word.size()) == word) {
          i_ += word.size();
          if (word == "true") v.value = true;
          else if (word == "false") v.value = false;
          return v;
        }
      }
      fail("unknown literal");
    } else {
      v = parse_number();
    }
    return v;
  }
  Json parse_number() {
    const std::size_t start = i_;
    bool is_float = false;
    if (i_ < s_.size() && s_[i_] == '-') ++i_;
    if (i_ >= s_.size() || !(s_[i_] >= '0' && s_[i_] <= '9')) fail("expected a value");
    while (i_ < s_.size()) {
      const char c = s_[i_];
      if (c >= '0' && c <= '9') {
        ++i_;
      } else if (c == '.' || c == 'e' || c == 'E' || c == '+' || c == '-') {
        is_float = true;
        ++i_;
      } else {
        break;
      }
    }
    const std::string tok(s_.substr(start, i_ - start));
    Json v;
    try {
      std::size_t used = 0;
      if (is_float) {
        v.value = std::stod(tok, &used);
      } else {
        v.value = static_cast<std::int64_t>(std::stoll(tok, &used));
      }
      if (used != tok.size()) fail("bad number '" + tok + "'");
    } catch (const std::logic_error&) {
      fail("bad number '" + tok + "'");
    }
    return v;
  }
  std::string parse_string() {
    expect('"');
    std::string out;
    for (;;) {
      if (i_ >= s_.size()) fail("unterminated string");
      const char c = s_[i_++];
      if (c == '"') break;
      if (static_cast<unsigned char>(c) < 0x20) fail("control character in string");
      if (c != '\\') {
        out += c;
        continue;
      }
      if (i_ >= s_.size()) fail("unterminated escape");
      const char e = s_[i_++];
      switch (e) {
        case '"': out += '"'; break;
        case '\\': out += '\\'; break;
        case '/': out += '/'; break;
        case 'b': out += '\b'; break;
        case 'f': out += '\f'; break;
        case 'n': out += '\n'; break;
        case 'r': out += '\r'; break;
        case 't': out += '\t'; break;
        case 'u': {
          std::uint32_t cp = parse_hex4();
          if (cp >= 0xD800 && cp < 0xDC00) {
            if (s_.substr(i_, 2) != "\\u") fail("lone surrogate");
            i_ += 2;
            const std::uint32_t lo = parse_hex4();
            if (lo < 0xDC00 || lo >= 0xE000) fail("bad surrogate pair");
            cp = 0x10000 + ((cp - 0xD800) << 10) + (lo - 0xDC00);
          }
          append_utf8(out, cp);
          break;
        }
        default: fail("bad escape");
      }
    }
    return out;
  }
  std::uint32_t parse_hex4() {
    if (i_ + 4 > s_.size()) fail("short \\u escape");
    std::uint32_t v = 0;
    for (int k = 0; k < 4; ++k) {
      const char h = s_[i_++];
      v <<= 4;
      if (h >= '0' && h <= '9') v |= static_cast<std::uint32_t>(h - '0');
      else if (h >= 'a' && h <= 'f') v |= static_cast<std::uint32_t>(h - 'a' + 10);
      else if (h >= 'A' && h <= 'F') v |= static_cast<std::uint32_t>(h - 'A' + 10);
      else fail("bad hex digit");
    }
    return v;
  }
  static void append_utf8(std::string& out, std::uint32_t cp) {
    if (cp < 0x80) {
      out += static_cast<char>(cp);
    } else if (cp < 0x800) {
      out += static_cast<char>(0xC0 | (cp >> 6));
      out += static_cast<char>(0x80 | (cp & 0x3F));
    } else if (cp < 0x10000) {
      out += static_cast<char>(0xE0 | (cp >> 12));
      out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
      out += static_cast<char>(0x80 | (cp & 0x3F));
    } else {
      out += static_cast<char>(0xF0 | (cp >> 18));
      out += static_cast<char>(0x80 | ((cp >> 12) & 0x3F));
      out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
      out += static_cast<char>(0x80 | (cp & 0x3F));
    }
  }
  std::string_view s_;
  std::string_view source_;
  std::size_t i_ = 0;
};
}  // namespace detail

/// Parses a JSON document; `source` names it in error messages.
inline Json parse_json(std::string_view text, std::string_view source = "json") {
  return detail::JsonParser(text, source).parse_document();
}

/// Writes s as a JSON string literal.
inline std::string json_quote(std::string_view s) {
  std::string out = "\"";
  for (const char c : s) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20) {
          static const char* hex = "0123456789abcdef";
          out += "\\u00";
          out += hex[(c >> 4) & 0xF];
          out += hex[c & 0xF];
        } else {
          out += c;
        }
    }
  }
  return out + "\"";
}

}  // namespace pprl::io
