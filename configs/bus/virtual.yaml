# python-can's virtual bus: threads of ONE process only. For unit tests.
name: virtual
interface: virtual
channel: immhil-virtual
bitrate: 1000000
