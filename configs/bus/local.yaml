# Default transport: immhil's AF_UNIX datagram python-can interface (immhil.bus.unixcan).
# Many processes on one host, no kernel module, no server, no network. The channel names the
# directory <tmp>/immhil-can/<channel> (a channel with "/" is a path).
name: local
interface: immhil_unix
channel: immhil0
bitrate: 1000000   # bit/s; informational: the socket transport has no bit timing
