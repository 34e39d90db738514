name: lane
