from common.node import run
from services.recorder.node import main

run(main, "recorder")
