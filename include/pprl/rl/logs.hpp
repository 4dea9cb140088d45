#pragma once
// The training logs' CSV files, one table of columns per file shared by the writer (the Trainer's CsvLog) and
// every reader (read_csv_columns, plotting programs): a column's name, its place and how its value is written are
// in one place, so that a column added, renamed or moved cannot leave a reader behind.
//   eval.csv    one row per evaluation (EvalRow)
//   losses.csv  one row per log_every steps: the updates' mean losses since the last row, the return and success
//               of the last 20 finished training episodes, and the speed (LossRow)
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <initializer_list>
#include <sstream>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

#include "pprl/core/error.hpp"

namespace pprl::rl {

/// One evaluation, as eval.csv holds it.
struct EvalRow {
  std::int64_t env_steps = 0, updates = 0;
  double wall_seconds = 0, mean_return = 0, return_ci_low = 0, return_ci_high = 0, success_rate = 0;
  std::int64_t episodes = 0;
  double success_ci_low = 0, success_ci_high = 0;
};
/// One loss row, as losses.csv holds it (recent_*: NaN before the first episode ends).
struct LossRow {
  std::int64_t env_steps = 0, updates = 0;
  double critic_loss = 0, actor_loss = 0, alpha_loss = 0, alpha = 0, aux_loss = 0, q_mean = 0, log_prob_mean = 0;
  double recent_return = 0, recent_success = 0, steps_per_second = 0;
};

/// A column of a CSV file of Row: its name and the member it holds (a count or a real number).
template <class Row>
struct CsvColumn {
  std::string_view name;
  std::int64_t Row::*count = nullptr;  ///< set for whole numbers
  double Row::*real = nullptr;         ///< set for real numbers
};

namespace detail {
template <class Row>
constexpr CsvColumn<Row> count_column(std::string_view n, std::int64_t Row::*m) {
  return {n, m, nullptr};
}
template <class Row>
constexpr CsvColumn<Row> real_column(std::string_view n, double Row::*m) {
  return {n, nullptr, m};
}
}  // namespace detail

/// eval.csv's columns, in file order.
inline constexpr std::array<CsvColumn<EvalRow>, 10> eval_columns{{
    detail::count_column("env_steps", &EvalRow::env_steps),
    detail::count_column("updates", &EvalRow::updates),
    detail::real_column("wall_seconds", &EvalRow::wall_seconds),
    detail::real_column("mean_return", &EvalRow::mean_return),
    detail::real_column("return_ci_low", &EvalRow::return_ci_low),
    detail::real_column("return_ci_high", &EvalRow::return_ci_high),
    detail::real_column("success_rate", &EvalRow::success_rate),
    detail::count_column("episodes", &EvalRow::episodes),
    detail::real_column("success_ci_low", &EvalRow::success_ci_low),
    detail::real_column("success_ci_high", &EvalRow::success_ci_high),
}};
/// losses.csv's columns, in file order.
inline constexpr std::array<CsvColumn<LossRow>, 12> loss_columns{{
    detail::count_column("env_steps", &LossRow::env_steps),
    detail::count_column("updates", &LossRow::updates),
    detail::real_column("critic_loss", &LossRow::critic_loss),
    detail::real_column("actor_loss", &LossRow::actor_loss),
    detail::real_column("alpha_loss", &LossRow::alpha_loss),
    detail::real_column("alpha", &LossRow::alpha),
    detail::real_column("aux_loss", &LossRow::aux_loss),
    detail::real_column("q_mean", &LossRow::q_mean),
    detail::real_column("log_prob_mean", &LossRow::log_prob_mean),
    detail::real_column("recent_return", &LossRow::recent_return),
    detail::real_column("recent_success", &LossRow::recent_success),
    detail::real_column("steps_per_second", &LossRow::steps_per_second),
}};

/// The table of a row type.
template <class Row>
constexpr const auto& csv_columns() {
  if constexpr (std::is_same_v<Row, EvalRow>)
    return eval_columns;
  else
    return loss_columns;
}

/// The file a row type's table is for (for messages).
template <class Row>
constexpr const char* csv_file_name() {
  return std::is_same_v<Row, EvalRow> ? "eval.csv" : "losses.csv";
}

/// The header line of Row's file (names joined by commas, a newline at the end).
template <class Row>
std::string csv_header() {
  std::string h;
  for (const auto& c : csv_columns<Row>()) {
    if (!h.empty()) h += ',';
    h += c.name;
  }
  return h + '\n';
}
/// One row (counts as integers, reals with 10 significant digits; NaN as "nan").
template <class Row>
std::string csv_line(const Row& r) {
  std::string line;
  char buf[40];
  for (const auto& c : csv_columns<Row>()) {
    if (!line.empty()) line += ',';
    if (c.count)
      std::snprintf(buf, sizeof buf, "%lld", static_cast<long long>(r.*(c.count)));
    else
      std::snprintf(buf, sizeof buf, "%.10g", r.*(c.real));
    line += buf;
  }
  return line + '\n';
}

/// The place of a column in Row's file (InvalidArgument for a name the table does not have).
template <class Row>
std::size_t csv_column_index(std::string_view name) {
  const auto& cols = csv_columns<Row>();
  for (std::size_t i = 0; i < cols.size(); ++i)
    if (cols[i].name == name) return i;
  throw InvalidArgument(pprl::detail::cat("no column '", name, "' in the table of ", csv_file_name<Row>()));
}

/// Reads some columns of a file written with Row's table, by name (each must be in the table: a reader asks only
/// for what the writer writes). The file's header must be the table's; returns one vector per requested column
/// (NaN where a value is "nan" or empty). An IoError names the file and the line that is wrong.
template <class Row>
std::vector<std::vector<double>> read_csv_columns(const std::filesystem::path& path,
                                                  std::initializer_list<std::string_view> names) {
  std::vector<std::size_t> at;
  for (auto n : names) at.push_back(csv_column_index<Row>(n));
  std::ifstream f(path);
  require<IoError>(f.good(), path.string(), ": cannot read");
  std::string line;
  require<IoError>(static_cast<bool>(std::getline(f, line)), path.string(), ": empty file (no header)");
  std::string want = csv_header<Row>();
  want.pop_back();
  require<IoError>(line == want, path.string(), ": the header is '", line, "', expected '", want, "'");
  std::vector<std::vector<double>> out(at.size());
  const std::size_t n_cols = csv_columns<Row>().size();
  std::size_t line_no = 1;
  while (std::getline(f, line)) {
    ++line_no;
    if (line.empty()) continue;
    std::vector<std::string> cells;
    std::stringstream ss(line);
    std::string cell;
    while (std::getline(ss, cell, ',')) cells.push_back(cell);
    if (!line.empty() && line.back() == ',') cells.emplace_back();
    require<IoError>(cells.size() == n_cols, path.string(), ": line ", line_no, " has ", cells.size(), " values, the "
                     "header ", n_cols);
    for (std::size_t k = 0; k < at.size(); ++k) {
      const std::string& c = cells[at[k]];
      double v = std::nan("");
      if (!c.empty() && c != "nan" && c != "-nan") {
        char* end = nullptr;
        v = std::strtod(c.c_str(), &end);
        require<IoError>(end && *end == '\0', path.string(), ": line ", line_no, " column '",
                         csv_columns<Row>()[at[k]].name, "' is '", c, "', not a number");
      }
      out[k].push_back(v);
    }
  }
  return out;
}

}  // namespace pprl::rl
