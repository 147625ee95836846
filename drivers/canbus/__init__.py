"""A CAN bus that spans processes: a broker on a Unix socket and a python-can interface plugin.

python-can's ``virtual`` interface only connects buses inside one process, and this
project's machines have no SocketCAN.  :mod:`nsbc_rt.drivers.canbus.broker` is a small broker
on a Unix domain stream socket; :class:`nsbc_rt.drivers.canbus.bus.IpcBus` is the
python-can interface (``interface="nsbc_ipc"``, registered through the ``can.interface``
entry point) that connects to it.  The wire record is :mod:`nsbc_rt.drivers.canbus.wire`.
"""
