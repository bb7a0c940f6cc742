# Sourced by the setup scripts that need a Debian package: `apt_install PACKAGE WHY` installs
# it with apt-get as root, or through sudo, or fails saying what to run.
apt_install() {
  local package=$1 why=$2
  echo "setup: installing Debian's $package $why" >&2
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$package" >/dev/null
  elif command -v sudo >/dev/null 2>&1; then
    sudo apt-get update -qq
    sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$package" >/dev/null
  else
    echo "setup: $package is missing and this user cannot install it; run: apt-get install $package" >&2
    return 1
  fi
}
