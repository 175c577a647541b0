"""A process that answers CAN frames: run ``python frame_echo_peer.py '<CanBusSettings JSON>'``.

Prints ``ready`` once its bus is open; for each frame with id 0x123 it prints
``received 123 <data hex>`` and sends the same data back with id 0x124. Ends when stdin closes.
"""

from __future__ import annotations

import json
import sys
import threading

import can

from drivers.canbus import CanBusSettings, open_can_bus

REQUEST_ID = 0x123
ANSWER_ID = 0x124


def main(argv: list[str]) -> int:
    bus = open_can_bus(CanBusSettings.from_mapping(json.loads(argv[1]), "bus settings argument"))
    stopped = threading.Event()

    def answer() -> None:
        while not stopped.is_set():
            message = bus.recv(0.2)
            if message is None or message.arbitration_id != REQUEST_ID:
                continue
            print(f"received {message.arbitration_id:x} {message.data.hex()}", flush=True)
            bus.send(can.Message(arbitration_id=ANSWER_ID, data=message.data, is_extended_id=False))

    worker = threading.Thread(target=answer, name="answer frames")
    worker.start()
    print("ready", flush=True)
    try:
        sys.stdin.read()
    finally:
        stopped.set()
        worker.join()
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
