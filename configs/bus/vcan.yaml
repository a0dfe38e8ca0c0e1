# SocketCAN on the virtual CAN interface vcan0 (Linux), set up with:
#   sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
# For a real adapter copy this file and set channel: can0 (bitrate set with ip link).
name: vcan
interface: socketcan
channel: vcan0
bitrate: 1000000
