<!-- lightslice-mi window room lit by an environment map (sky.exr, made by make_sky.py) through its
     glazed windows (glazing.xml), on a 120 m x 120 m ground plane. Authored for this project (CC0). -->
<scene version="3.0.0">
    <default name="integrator" value="path"/>
    <default name="max_depth" value="8"/>
    <default name="spp" value="16"/>
    <default name="resx" value="320"/>
    <default name="resy" value="180"/>
    <default name="ground" value="60"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <include filename="room.xml"/>
    <include filename="glazing.xml"/>

    <shape type="rectangle"> <!-- ground, half-size $ground m -->
        <transform name="to_world"><scale x="$ground" y="$ground"/><rotate x="1" angle="-90"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.30, 0.28, 0.22"/></bsdf>
    </shape>

    <emitter type="envmap">
        <string name="filename" value="sky.exr"/>
        <float name="scale" value="3"/>
    </emitter>
</scene>
