#include <doctest/doctest.h>

#include <cstring>
#include <filesystem>
#include <fstream>

#include "pprl/io/safetensors.hpp"

using namespace pprl;
using namespace pprl::io;

namespace {
std::vector<std::uint8_t> make_file(const std::string& header, std::size_t data_bytes) {
  std::vector<std::uint8_t> out(8 + header.size() + data_bytes, 0);
  const std::uint64_t n = header.size();
  std::memcpy(out.data(), &n, 8);
  std::memcpy(out.data() + 8, header.data(), header.size());
  return out;
}
}  // namespace

TEST_CASE("JSON parser accepts valid documents and rejects malformed ones with the byte offset") {
  const auto j = parse_json(R"({"a": [1, -2, 3.5e1], "b": {"c": "x\"\u00e9"}, "t": true, "n": null})");
  REQUIRE(j.is_object());
  CHECK(j.object().at("a").array()[1].integer() == -2);
  CHECK(std::get<double>(j.object().at("a").array()[2].value) == 35.0);
  CHECK(j.object().at("b").object().at("c").string() == "x\"\xc3\xa9");
  CHECK_THROWS_WITH_AS(parse_json(R"({"a": 1,})", "h"), doctest::Contains("h: malformed JSON header at byte"),
                       IoError);
  CHECK_THROWS_AS(parse_json(R"({"a": 1, "a": 2})"), IoError);
  CHECK_THROWS_AS(parse_json(R"({"a": 1} x)"), IoError);
  CHECK_THROWS_AS(parse_json(R"({"a": tru})"), IoError);
  CHECK_THROWS_AS(parse_json(R"(["unterminated)"), IoError);
  CHECK_THROWS_AS(parse_json(std::string(100, '[')), IoError);
}

TEST_CASE("safetensors round trip with metadata, several dtypes and the exact layout") {
  const std::vector<float> a{1.5f, -2.f, 3.f, 4.f, 5.f, 6.f};
  const std::vector<std::int64_t> b{7, -8};
  const bool c[3] = {true, false, true};
  const auto bytes = serialize_safetensors(
      {TensorRef::of("w", {2, 3}, a.data()), TensorRef::of("idx", {2}, b.data()), TensorRef::of("mask", {3}, c)},
      {{"format", "pt"}});
  std::uint64_t n = 0;
  std::memcpy(&n, bytes.data(), 8);
  CHECK((8 + n) % 8 == 0);
  CHECK(bytes.size() == 8 + n + 24 + 16 + 3);
  const auto st = SafeTensors::parse(bytes, "mem");
  CHECK(st.names() == std::vector<std::string>{"idx", "mask", "w"});
  CHECK(st.get<float>("w") == a);
  CHECK(st.get<double>("w", {2, 3})[0] == 1.5);
  CHECK(st.get<std::int64_t>("idx") == b);
  CHECK(st.get<std::uint8_t>("mask") == std::vector<std::uint8_t>{1, 0, 1});
  CHECK(st.metadata().at("format") == "pt");
  CHECK(st.info("w").shape == std::vector<std::int64_t>{2, 3});
  CHECK_THROWS_WITH_AS(st.get<float>("w", {3, 2}), "mem: tensor 'w' has shape [2, 3], expected [3, 2]", ShapeError);
  CHECK_THROWS_AS(st.get<float>("idx"), IoError);
  CHECK_THROWS_WITH_AS(st.get<float>("nope"), doctest::Contains("no tensor named 'nope'"), IoError);
}

TEST_CASE("safetensors parsing is strict") {
  SUBCASE("shorter than the length field") {
    CHECK_THROWS_WITH_AS(SafeTensors::parse({1, 2, 3}, "f"), doctest::Contains("f: truncated"), IoError);
  }
  SUBCASE("header longer than the file") {
    auto bytes = make_file(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}})", 4);
    bytes.resize(20);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"), doctest::Contains("header says"), IoError);
  }
  SUBCASE("data truncated") {
    auto bytes = make_file(R"({"w":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})", 8);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"), doctest::Contains("tensor 'w': truncated"), IoError);
  }
  SUBCASE("byte count does not match the shape") {
    auto bytes = make_file(R"({"w":{"dtype":"F32","shape":[3],"data_offsets":[0,16]}})", 16);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"), doctest::Contains("needs 12 bytes"), IoError);
  }
  SUBCASE("overlap") {
    auto bytes = make_file(
        R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
        12);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"), doctest::Contains("overlaps"), IoError);
  }
  SUBCASE("trailing bytes not covered") {
    auto bytes = make_file(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}})", 8);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"), doctest::Contains("cover 4"), IoError);
  }
  SUBCASE("unknown dtype, missing key, bad shape") {
    CHECK_THROWS_AS(SafeTensors::parse(make_file(R"({"a":{"dtype":"Q7","shape":[1],"data_offsets":[0,1]}})", 1)),
                    IoError);
    CHECK_THROWS_AS(SafeTensors::parse(make_file(R"({"a":{"dtype":"F32","shape":[1]}})", 4)), IoError);
    CHECK_THROWS_AS(SafeTensors::parse(make_file(R"({"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}})", 4)),
                    IoError);
    CHECK_THROWS_AS(SafeTensors::parse(make_file(R"([1,2])", 0)), IoError);
  }
}

TEST_CASE("atomic save keeps the previous file when the new one cannot be written") {
  const auto dir = std::filesystem::temp_directory_path() / "pprl_test_io";
  std::filesystem::create_directories(dir);
  const auto path = dir / "ckpt.safetensors";
  const float v[2] = {1.f, 2.f};
  save_safetensors(path, {TensorRef::of("v", {2}, v)});
  CHECK(SafeTensors::load(path).get<float>("v") == std::vector<float>{1.f, 2.f});
  CHECK(!std::filesystem::exists(dir / "ckpt.safetensors.tmp"));
  // A directory where the temporary file should go makes the write fail; the old file survives.
  std::filesystem::create_directories(dir / "ckpt.safetensors.tmp");
  const float w[2] = {3.f, 4.f};
  CHECK_THROWS_AS(save_safetensors(path, {TensorRef::of("v", {2}, w)}), IoError);
  CHECK(SafeTensors::load(path).get<float>("v") == std::vector<float>{1.f, 2.f});
  std::filesystem::remove_all(dir);
  CHECK_THROWS_WITH_AS(SafeTensors::load(dir / "missing.safetensors"), doctest::Contains("cannot open"), IoError);
}
