# Default transport: immhil's AF_UNIX datagram python-can interface (immhil.bus.unixcan).
# Many processes of one user on one host, no kernel module, no server, no network. The channel
# names the directory <base>/<channel>, <base> being $XDG_RUNTIME_DIR/immhil-can or
# <tmp>/immhil-can-<uid> (a channel with "/" is that path).
name: local
interface: immhil_unix
channel: immhil0
bitrate: 1000000   # bit/s; informational: the socket transport has no bit timing
