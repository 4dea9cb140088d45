#include <doctest/doctest.h>
#include "temp_path.hpp"

#include <cstring>
#include <filesystem>
#include <fstream>

#include "pprl/io/safetensors.hpp"
#include "pprl/io/state_dict.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/mlp.hpp"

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
  SUBCASE("a shape whose element count overflows (found by tests/fuzz/fuzz_safetensors)") {
    // 2^32 x 2^32 elements overflowed int64 in numel() (undefined behaviour) before the byte count was compared
    auto bytes = make_file(R"({"a":{"dtype":"F64","shape":[4294967296,4294967296],"data_offsets":[0,8]}})", 8);
    CHECK_THROWS_WITH_AS(SafeTensors::parse(bytes, "f"),
                         "f: tensor 'a': shape [4294967296, 4294967296] of F64 needs more than the 8 bytes of the "
                         "data section",
                         IoError);
    // a zero dimension makes any other dimension harmless
    bytes = make_file(R"({"a":{"dtype":"F32","shape":[0,9223372036854775807],"data_offsets":[0,0]}})", 0);
    CHECK(SafeTensors::parse(bytes, "f").get<float>("a").empty());
  }
}

TEST_CASE("atomic save keeps the previous file when the new one cannot be written") {
  const auto dir = test::unique_temp_path("test_io");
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

namespace {
using SmallMlp = nn::Mlp<float, nn::WithBatchNorm, nn::ReLU, 4, 8, 3>;

// Every parameter and buffer of a module as name -> values.
template <class M>
std::map<std::string, std::vector<float>> snapshot(M& m) {
  std::map<std::string, std::vector<float>> out;
  auto add = [&](const std::string& name, auto& t) {
    out[name] = std::vector<float>(t.value.data(), t.value.data() + t.value.size());
  };
  m.for_each_param(add);
  m.for_each_buffer(add);
  return out;
}

// A module's tensors under other names: rename(model key) gives the checkpoint key, "" drops the tensor;
// `extra` adds tensors the model does not have.
template <class M, class F>
SafeTensors renamed_checkpoint(M& m, F rename, const std::map<std::string, std::vector<float>>& extra = {}) {
  const auto values = snapshot(m);
  std::map<std::string, std::vector<std::int64_t>> shapes;
  auto shape = [&](const std::string& name, auto& t) { shapes[name] = t.shape; };
  m.for_each_param(shape);
  m.for_each_buffer(shape);
  std::vector<TensorRef> refs;
  for (const auto& [name, v] : values) {
    const std::string key = rename(name);
    if (!key.empty()) refs.push_back(TensorRef::of<float>(key, shapes.at(name), v.data()));
  }
  for (const auto& [name, v] : extra)
    refs.push_back(TensorRef::of<float>(name, {static_cast<std::int64_t>(v.size())}, v.data()));
  return SafeTensors::parse(serialize_safetensors(refs), "renamed");
}
}  // namespace

TEST_CASE("NameMap maps checkpoint keys to model keys: exact rules, then the longest prefix, else unchanged") {
  NameMap map;
  map.prefix("gpt_encoder.transformer_encoder.", "transformer_encoder.")
      .prefix("gpt_encoder.", "enc.")
      .rename("gpt_encoder.transformer_encoder.blocks.0.x", "special")
      .skip("critic.");
  CHECK(map("gpt_encoder.transformer_encoder.blocks.1.attn.in_proj_weight") ==
        "transformer_encoder.blocks.1.attn.in_proj_weight");
  CHECK(map("gpt_encoder.norm.weight") == "enc.norm.weight");
  CHECK(map("gpt_encoder.transformer_encoder.blocks.0.x") == "special");
  CHECK(map("tokenizer.mlp_1.lins.0.weight") == "tokenizer.mlp_1.lins.0.weight");
  CHECK(map.skipped("critic.q1.weight"));
  CHECK(!map.skipped("tokenizer.critic.weight"));
  CHECK(NameMap{}.empty());
  const NameMap from_std = std::map<std::string, std::string>{{"a.weight", "b.weight"}};
  CHECK(from_std("a.weight") == "b.weight");
  CHECK(from_std("a.bias") == "a.bias");
}

TEST_CASE("load_state_dict through a name map: prefix and exact renames, saved module reloaded") {
  Rng rng(3), rng2(4);
  SmallMlp src(rng), dst(rng2);
  // give the BN statistics distinct values so that buffers are checked too
  src.for_each_buffer([&](const std::string&, auto& b) {
    for (Eigen::Index i = 0; i < b.value.size(); ++i) b.value.data()[i] = 0.5f + 0.25f * static_cast<float>(i);
  });
  REQUIRE(snapshot(src) != snapshot(dst));
  const auto dir = test::unique_temp_path("test_namemap");
  std::filesystem::create_directories(dir);

  SUBCASE("prefix rule") {
    // the checkpoint's module sits under "agent.encoder." and calls the norms "bn."
    const auto st = renamed_checkpoint(src, [](const std::string& n) {
      return "agent.encoder." + (n.starts_with("norms.") ? "bn." + n.substr(6) : n);
    });
    std::vector<TensorRef> refs;
    std::vector<std::vector<float>> keep;
    for (const auto& n : st.names()) {
      keep.push_back(st.get<float>(n));
      refs.push_back(TensorRef::of<float>(n, st.info(n).shape, keep.back().data()));
    }
    const auto path = dir / "renamed.safetensors";
    save_safetensors(path, refs);
    // without the map nothing matches
    CHECK_THROWS_AS(load_state_dict(dst, path), IoError);
    NameMap map;
    map.prefix("agent.encoder.", "").prefix("agent.encoder.bn.", "norms.");
    load_state_dict(dst, path, map);
    CHECK(snapshot(dst) == snapshot(src));
  }
  SUBCASE("exact renames from a std::map, and skipped keys") {
    const auto st = renamed_checkpoint(
        src, [](const std::string& n) { return n == "lins.1.weight" ? std::string("head.w") : n; },
        {{"critic.q.weight", {1.f, 2.f}}});
    const std::map<std::string, std::string> exact{{"head.w", "lins.1.weight"}};
    // the critic tensor is unused: strict refuses, the skip rule leaves it out
    CHECK_THROWS_WITH_AS(load_state_dict(dst, st, exact), doctest::Contains("'critic.q.weight' is not part of the model"),
                         IoError);
    NameMap map(exact);
    map.skip("critic.");
    load_state_dict(dst, st, map);
    CHECK(snapshot(dst) == snapshot(src));
  }
  SUBCASE("two checkpoint keys renamed to the same model key are refused") {
    const auto st = renamed_checkpoint(src, [](const std::string& n) { return "m." + n; },
                                       {{"lins.0.bias", std::vector<float>(8, 1.f)}});
    const auto before = snapshot(dst);
    NameMap map;
    map.prefix("m.", "");
    CHECK_THROWS_WITH_AS(load_state_dict(dst, st, map),
                         doctest::Contains("checkpoint tensors 'lins.0.bias' and 'm.lins.0.bias' are both renamed to "
                                           "'lins.0.bias'"),
                         IoError);
    CHECK(snapshot(dst) == before);
  }
  std::filesystem::remove_all(dir);
}

TEST_CASE("load_state_dict reports every unmatched key on both sides and changes nothing") {
  Rng rng(5), rng2(6);
  SmallMlp src(rng), dst(rng2);
  // three model tensors lack a checkpoint entry (two renamed wrongly, one dropped), three checkpoint tensors
  // are unknown to the model (the two wrong names and one extra)
  const auto st = renamed_checkpoint(
      src,
      [](const std::string& n) -> std::string {
        if (n == "lins.1.weight") return "lins.one.weight";
        if (n == "norms.0.running_var") return "norms.0.running_variance";
        if (n == "lins.0.bias") return "";
        return n;
      },
      {{"extra.scale", {1.f}}});
  const auto before = snapshot(dst);
  std::string msg;
  try {
    load_state_dict(dst, st);
    FAIL("no throw");
  } catch (const IoError& e) {
    msg = e.what();
  }
  INFO(msg);
  CHECK(msg.starts_with("renamed: the checkpoint does not match the model (3 model tensors missing from the "
                        "checkpoint, 3 checkpoint tensors not used by the model):"));
  // model side
  CHECK(msg.find("checkpoint has no tensor 'lins.1.weight' (the model needs shape [3, 8])") != std::string::npos);
  CHECK(msg.find("checkpoint has no tensor 'lins.0.bias' (the model needs shape [8])") != std::string::npos);
  CHECK(msg.find("checkpoint has no tensor 'norms.0.running_var' (the model needs shape [8])") != std::string::npos);
  // checkpoint side
  CHECK(msg.find("checkpoint tensor 'lins.one.weight' is not part of the model, shape [3, 8]") != std::string::npos);
  CHECK(msg.find("checkpoint tensor 'norms.0.running_variance' is not part of the model") != std::string::npos);
  CHECK(msg.find("checkpoint tensor 'extra.scale' is not part of the model") != std::string::npos);
  CHECK(std::count(msg.begin(), msg.end(), '\n') == 6);  // one line per problem
  CHECK(snapshot(dst) == before);

  // not strict: only the model side is an error, still every key of it
  try {
    load_state_dict(dst, st, /*strict=*/false);
    FAIL("no throw");
  } catch (const Error& e) {
    msg = e.what();
  }
  CHECK(msg.find("(3 model tensors missing from the checkpoint):") != std::string::npos);
  CHECK(msg.find("'lins.1.weight'") != std::string::npos);
  CHECK(msg.find("'lins.0.bias'") != std::string::npos);
  CHECK(msg.find("'norms.0.running_var'") != std::string::npos);
  CHECK(msg.find("not part of the model") == std::string::npos);
  CHECK(snapshot(dst) == before);

  // through a name map the messages say that the names were renamed
  NameMap map;
  map.prefix("lins.one.", "lins.1.");
  try {
    load_state_dict(dst, st, map);
    FAIL("no throw");
  } catch (const Error& e) {
    msg = e.what();
  }
  CHECK(msg.find("(2 model tensors missing from the checkpoint, 2 checkpoint tensors not used by the model)") !=
        std::string::npos);
  CHECK(msg.find("checkpoint has no tensor 'lins.0.bias' after renaming") != std::string::npos);
  CHECK(msg.find("'lins.1.weight'") == std::string::npos);  // found through the rule
  CHECK(snapshot(dst) == before);
}

TEST_CASE("a mismatch that a prefix rule would fix comes with the rule as a hint") {
  Rng rng(9), rng2(10);
  SmallMlp src(rng), dst(rng2);
  // the reference's keys carry an extra module prefix on the linear layers only
  const auto st = renamed_checkpoint(src, [](const std::string& n) {
    return n.starts_with("lins.") ? "gpt_encoder.transformer_encoder." + n : n;
  });
  try {
    load_state_dict(dst, st);
    FAIL("no throw");
  } catch (const IoError& e) {
    const std::string msg = e.what();
    INFO(msg);
    CHECK(msg.find("(4 model tensors missing from the checkpoint, 4 checkpoint tensors not used by the model)") !=
          std::string::npos);
    CHECK(msg.find("hint: NameMap().prefix(\"gpt_encoder.transformer_encoder.\", \"\") would pair 4 of these keys") !=
          std::string::npos);
  }
  NameMap map;
  map.prefix("gpt_encoder.transformer_encoder.", "");
  load_state_dict(dst, st, map);
  CHECK(snapshot(dst) == snapshot(src));
  // a shared last component alone ("weight") is no evidence: no hint
  CHECK(!pprl::io::detail::prefix_rule_between("a.weight", "b.weight"));
  CHECK(pprl::io::detail::prefix_rule_between("x.lin.weight", "lin.weight") ==
        std::make_pair(std::string("x."), std::string("")));
  CHECK(pprl::io::detail::prefix_rule_between("blocks.0.attn.w", "enc.blocks.0.attn.w") ==
        std::make_pair(std::string(""), std::string("enc.")));
  CHECK(!pprl::io::detail::prefix_rule_between("xlin.weight", "lin.weight"));  // "xlin" is not a prefix
}

TEST_CASE("load_state_dict lists several shape mismatches as one ShapeError, with the renamed key") {
  Rng rng(7), rng2(8);
  nn::Mlp<float, nn::WithBatchNorm, nn::ReLU, 4, 8, 3> small(rng);
  nn::Mlp<float, nn::WithBatchNorm, nn::ReLU, 5, 8, 2> other(rng2);
  const auto st = renamed_checkpoint(small, [](const std::string& n) { return "net." + n; });
  const auto before = snapshot(other);
  NameMap map;
  map.prefix("net.", "");
  try {
    load_state_dict(other, st, map);
    FAIL("no throw");
  } catch (const ShapeError& e) {
    const std::string msg = e.what();
    INFO(msg);
    CHECK(msg.find("(3 shape mismatches)") != std::string::npos);
    CHECK(msg.find("parameter 'lins.0.weight' has shape [8, 4] in the checkpoint, the model expects [8, 5] "
                   "(checkpoint tensor 'net.lins.0.weight')") != std::string::npos);
    CHECK(msg.find("parameter 'lins.1.weight' has shape [3, 8] in the checkpoint, the model expects [2, 8]") !=
          std::string::npos);
    CHECK(msg.find("parameter 'lins.1.bias' has shape [3] in the checkpoint, the model expects [2]") !=
          std::string::npos);
  }
  CHECK(snapshot(other) == before);
}

namespace {
std::string convert_dir() { return std::string(PPRL_TEST_DATA_DIR) + "/convert/"; }
nn::Mat<float> matrix(const SafeTensors& st, const std::string& name) {
  const auto& shape = st.info(name).shape;
  REQUIRE(shape.size() == 2);
  const auto v = st.get<float>(name);
  nn::Mat<float> m(shape[0], shape[1]);
  std::copy(v.begin(), v.end(), m.data());
  return m;
}
}  // namespace

TEST_CASE("a PyG MLP converted by tools/convert_torch.py loads into nn::Mlp and reproduces torch's eval output") {
  // tests/data/convert/mlp_bn*: written by tools/gen_convert_fixtures.py (PyTorch 1.13); the BatchNorm wrapper's
  // norms.0.module.* keys are renamed to norms.0.*, num_batches_tracked dropped.
  const auto st = SafeTensors::load(convert_dir() + "mlp_bn.safetensors");
  CHECK(st.names() == std::vector<std::string>{"lins.0.bias", "lins.0.weight", "lins.1.bias", "lins.1.weight",
                                               "norms.0.bias", "norms.0.running_mean", "norms.0.running_var",
                                               "norms.0.weight"});
  Rng rng(11);
  SmallMlp mlp(rng);
  load_state_dict(mlp, st);  // strict
  // the running statistics were moved by three train-mode forwards: they are not the defaults
  CHECK(mlp.norms[boost::hana::int_c<0>].running_var.value(0, 0) != 1.f);
  const auto io = SafeTensors::load(convert_dir() + "mlp_bn_io.safetensors");
  const nn::Mat<float> x = matrix(io, "input"), expected = matrix(io, "output");
  REQUIRE(x.cols() == 4);
  nn::Mat<float> y(x.rows(), 3);
  mlp.forward(x, y, nn::Mode::eval);
  CHECK((y - expected).cwiseAbs().maxCoeff() <= 1e-5f);
  CHECK(expected.cwiseAbs().maxCoeff() > 0.1f);  // not a trivial output
}

TEST_CASE("a Conv1d(D, K*P, 1) head converted to a [K*P, D] weight loads into nn::Linear through a prefix rule") {
  const auto st = SafeTensors::load(convert_dir() + "head.safetensors");
  CHECK(st.info("prediction_head.weight").shape == std::vector<std::int64_t>{6, 8});
  nn::Linear<8, 6, float> head;
  NameMap map;
  map.prefix("prediction_head.", "");
  load_state_dict(head, st, map);
  const auto io = SafeTensors::load(convert_dir() + "head_io.safetensors");
  const nn::Mat<float> x = matrix(io, "input"), expected = matrix(io, "output");
  nn::Mat<float> y(x.rows(), 6);
  head.forward(x, y);
  CHECK((y - expected).cwiseAbs().maxCoeff() <= 1e-5f);
}
