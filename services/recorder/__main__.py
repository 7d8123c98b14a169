from common.node import run

run("services.recorder.node", "recorder")
