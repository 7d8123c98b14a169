from common.node import run
from services.tracker.node import main

run(main, "tracker")
