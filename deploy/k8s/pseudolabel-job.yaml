# The pseudo-label job as a Kubernetes Indexed Job: one pod per shard, each labelling the frames
# whose id hashes to its index (anyd reads JOB_COMPLETION_INDEX of JOB_COMPLETIONS), into a
# directory of its own on a shared volume. A pod that is killed, evicted or whose node goes away
# is started again and resumes its shard from that directory's journal.
# Then, once every index has completed, merge (deploy/README.md):
#   anyd pseudolabel merge --out /out/merged /out/shard-0 /out/shard-1 ... /out/shard-7
# The image is named by digest: `scripts/image.sh` prints it; replace the one below.
apiVersion: batch/v1
kind: Job
metadata:
  name: anyd-pseudolabel
  labels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: pseudolabel }
spec:
  completionMode: Indexed          # sets JOB_COMPLETION_INDEX in each pod
  completions: 8                   # the shard count; JOB_COMPLETIONS below must say the same
  parallelism: 8
  backoffLimitPerIndex: 4          # a shard that keeps failing stops alone, the others go on
  maxFailedIndexes: 1
  podFailurePolicy:
    rules:
      # Exit 2 is a bad argument or input (the message says which): retrying cannot help.
      - action: FailIndex
        onExitCodes: { containerName: pseudolabel, operator: In, values: [2] }
      # Evicted or preempted pods do not count against the index's retries.
      - action: Ignore
        onPodConditions: [{ type: DisruptionTarget, status: "True" }]
  template:
    metadata:
      labels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: pseudolabel }
    spec:
      restartPolicy: Never
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001 }
      containers:
        - name: pseudolabel
          image: registry.example/anyd@sha256:0000000000000000000000000000000000000000000000000000000000000000
          env:
            - name: JOB_COMPLETIONS
              value: "8"
          # The image's entrypoint is anyd. Exit code 3 (some frames failed: they are listed in
          # failed.jsonl) is a finished shard too, hence --failed-frames-ok (the image has no shell).
          args:
            - pseudolabel
            - run
            - --manifest=/data/pool/manifest.jsonl
            - --out=/out/shard-$(JOB_COMPLETION_INDEX)
            - --progress=log
            - --failed-frames-ok
          resources:
            requests: { cpu: "4", memory: 2Gi }
            limits: { memory: 4Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: data, mountPath: /data, readOnly: true }
            - { name: out, mountPath: /out }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - { name: data, persistentVolumeClaim: { claimName: anyd-frames, readOnly: true } }
        - { name: out, persistentVolumeClaim: { claimName: anyd-pseudolabels } }
        - { name: tmp, emptyDir: {} }
