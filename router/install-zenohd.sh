#!/usr/bin/env bash
# Install zenohd 1.10.2 (Zenoh's router, in Rust) and its storage-manager plugin into a cache
# folder, once; router/zenohd.json5 runs them in the role of `kites router`.
#
#   router/install-zenohd.sh        # into /var/cache/kites/zenohd, or $KITES_ZENOHD_CACHE
#   "$cache/bin/zenohd" -c router/zenohd.json5
#
# It builds from crates.io with cargo: about 20 minutes of both cores on a 2-core machine
# (zenohd about 12, the plugin about 8 more), under `nice` so others still get the CPU. When
# both are in the cache it does nothing. The plugin is a shared library, which `cargo install`
# cannot build, so its crate's source is fetched through a throw-away manifest that depends on
# it and built in a copy. zenohd loads a plugin only if it was built by the same rustc, from the
# same zenoh version with the same zenoh features, so both are built here by one toolchain, each
# from the Cargo.lock it was published with (the two differ in one crate out of about 380), in one
# target folder, so what they share is compiled once. The target folder is removed at the end.
#
# Environment: KITES_ZENOHD_CACHE (the cache folder), KITES_ZENOHD_NICE (niceness, default 10),
# CARGO_BUILD_JOBS (parallel jobs, cargo's default: all cores).
set -euo pipefail

version=1.10.2
plugin_crate=zenoh-plugin-storage-manager
plugin_lib=libzenoh_plugin_storage_manager.so
cache="${KITES_ZENOHD_CACHE:-/var/cache/kites/zenohd}"
nice_level="${KITES_ZENOHD_NICE:-10}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

say() { echo "install-zenohd: $*" >&2; }
fail() { say "error: $*"; exit 1; }

zenohd_ok() {
  local reported
  reported="$("$cache/bin/zenohd" --version 2>/dev/null)" || return 1
  [[ $reported == *"$version"* ]]
}
installed() { zenohd_ok && [ -f "$cache/lib/$plugin_lib" ]; }

if installed; then
  say "zenohd $version and $plugin_lib are already in $cache"
  exit 0
fi
command -v cargo >/dev/null || fail "cargo is missing: install Rust (https://rustup.rs), then run this again"
mkdir -p "$cache/bin" "$cache/lib" "$cache/build"
# One install at a time: a second run waits here, then finds everything in place.
exec 9>"$cache/.install.lock"
flock 9
if installed; then
  say "zenohd $version and $plugin_lib are already in $cache"
  exit 0
fi

build="$cache/build"
export CARGO_TARGET_DIR="$build/target"
run() { nice -n "$nice_level" "$@"; }

if ! zenohd_ok; then
  say "building zenohd $version into $cache/bin (about 12 minutes on 2 cores)"
  run cargo install zenohd --version "$version" --locked --root "$cache"
fi

say "fetching the source of $plugin_crate $version"
fetch="$build/fetch"
mkdir -p "$fetch/src"
cat >"$fetch/Cargo.toml" <<EOF
[package]
name = "kites-fetch-storage-manager"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
$plugin_crate = "=$version"
EOF
: >"$fetch/src/lib.rs"
cargo fetch --manifest-path "$fetch/Cargo.toml"
manifest="$(cargo metadata --format-version 1 --manifest-path "$fetch/Cargo.toml" |
  grep -o "\"manifest_path\":\"[^\"]*/$plugin_crate-$version/Cargo.toml\"" | cut -d'"' -f4)"
[ -f "$manifest" ] || fail "cannot find the source of $plugin_crate $version after cargo fetch"
src="$build/$plugin_crate-$version"
rm -rf "$src"
cp -r "$(dirname "$manifest")" "$src"

# The crate ships the Cargo.lock it was published with (zenoh's own, as zenohd's is): build
# against it, as `cargo install --locked` does for zenohd.
locked=()
[ -f "$src/Cargo.lock" ] && locked=(--locked)

say "building $plugin_lib $version (about 8 minutes on 2 cores)"
run cargo build --release --lib "${locked[@]}" --manifest-path "$src/Cargo.toml"
cp "$CARGO_TARGET_DIR/release/$plugin_lib" "$cache/lib/$plugin_lib"
# zenohd looks next to itself first (search_dirs: current_exe_parent), whatever the cache is
ln -sf "../lib/$plugin_lib" "$cache/bin/$plugin_lib"

say "checking that zenohd loads the plugin"
log="$build/check.log"
RUST_LOG=info timeout 20 "$cache/bin/zenohd" -c "$here/zenohd.json5" -l tcp/127.0.0.1:0 \
  --plugin-search-dir "$cache/lib" >"$log" 2>&1 &
check=$!
for _ in $(seq 100); do
  grep -q "Successfully started plugin storage_manager" "$log" && break
  kill -0 "$check" 2>/dev/null || break
  sleep 0.1
done
kill "$check" 2>/dev/null || true
wait "$check" 2>/dev/null || true
grep -q "Successfully started plugin storage_manager" "$log" || fail "zenohd did not load the plugin; see $log"

rm -rf "$build/target" "$src" "$fetch"
say "done: $cache/bin/zenohd and $cache/lib/$plugin_lib"
