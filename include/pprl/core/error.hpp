#pragma once
// Errors raised by pprl. Every public check throws one of these with a message that says what was wrong and
// where; catch pprl::Error for all of them (e.what() gives the message), or the standard base
// (std::invalid_argument / std::runtime_error, and std::exception).
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

namespace pprl {

/// Common base of every pprl exception, mixed in beside the standard exception type. It is not itself a
/// std::exception (the concrete types already have exactly one std::exception base through the standard class
/// they derive from; a second one would make `catch (const std::exception&)` ambiguous and stop matching), but it
/// has the same what(): each concrete type's what() overrides both this one and std::exception's.
struct Error {
  virtual ~Error() = default;
  /// The message (the same text as the standard base's what()).
  virtual const char* what() const noexcept = 0;
};

/// Bad input from the caller: shapes, sizes, values, configurations.
class InvalidArgument : public std::invalid_argument, public Error {
 public:
  using std::invalid_argument::invalid_argument;
  const char* what() const noexcept override { return std::invalid_argument::what(); }
};

/// A tensor or buffer whose shape does not match what the component expects.
class ShapeError : public InvalidArgument {
 public:
  using InvalidArgument::InvalidArgument;
};

/// A file or stream that cannot be read or written (truncated, inconsistent, I/O failure).
class IoError : public std::runtime_error, public Error {
 public:
  using std::runtime_error::runtime_error;
  const char* what() const noexcept override { return std::runtime_error::what(); }
};

namespace detail {
/// Concatenates anything streamable into one message string.
template <class... Args>
std::string cat(Args&&... args) {
  std::ostringstream os;
  (os << ... << std::forward<Args>(args));
  return os.str();
}
}  // namespace detail

/// Throws E with the streamed message when cond is false.
template <class E = InvalidArgument, class... Args>
inline void require(bool cond, Args&&... args) {
  if (!cond) throw E(detail::cat(std::forward<Args>(args)...));
}

}  // namespace pprl
