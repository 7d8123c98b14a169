from common.node import run

run("services.tracker.node", "tracker")
